# One image (settle-tuner) for every Settle process: HAL nodes, the tuning service, headless
# jobs. Built from the wheel, so the image runs what tests/test_packaging.py installs and runs
# (the package data, the `settle` entry point), never the source tree.
FROM python:3.11-slim AS wheel
WORKDIR /src
COPY . .
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM python:3.11-slim
COPY --from=wheel /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels \
    # compile the numba kernels once, from the installed package: their cache lives next to
    # it in site-packages, so no container pays the ~10 s compile at start-up (the stage's
    # sample loop, the certificate's segment screen and full check, and the GP likelihood's
    # passes, compiled at import)
    && python -c "from services.bench.sim import measure; measure(repetitions=1, rounds=1)" \
    && python -c "import optimizer.feasibility.compiled_check, optimizer.matern_kernel" \
    && useradd --system --uid 10001 --home-dir /data settle \
    && mkdir -p /data/runs && chown -R settle /data
USER settle
WORKDIR /data
ENV PYTHONUNBUFFERED=1
EXPOSE 8000
# docker stop sends SIGTERM: settle turns running jobs into `interrupted` (resumable), closes
# the logs and stops its child nodes before it exits (give it stop_grace_period)
STOPSIGNAL SIGTERM
ENTRYPOINT ["settle"]
CMD ["--help"]
