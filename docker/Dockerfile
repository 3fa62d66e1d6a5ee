# One image for every Settle process: HAL nodes, the tuning service, headless jobs.
FROM python:3.11-slim
WORKDIR /opt/settle
COPY pyproject.toml README.md ./
COPY hal hal
COPY optimizer optimizer
COPY sim_backend sim_backend
COPY services services
RUN pip install --no-cache-dir . \
    # compile the numba kernels once at build time; the cache lives next to the package
    && python -c "from services.bench.sim import measure; measure(repetitions=1, rounds=1)"
ENV PYTHONUNBUFFERED=1
ENTRYPOINT ["settle"]
CMD ["--help"]
