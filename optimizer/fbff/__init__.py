"""Simultaneous reset feedback and filtered feedforward design on the plant FRF (seed 004).

* :mod:`~optimizer.fbff.feedforward` — ``C_ff(jf) = [sum a_k (j 2 pi f)^(k-1)] C_ff*(z)``
  (seed eqs. 6-7), vectorised over candidates;
* :mod:`~optimizer.fbff.ff_fit` — the two automated FRF fits of seed Fig. 3;
* :mod:`~optimizer.fbff.bound` — the engineer's bound ``W_fb&ff(f, f1)`` and the largest
  ``f1`` a design meets;
* :mod:`~optimizer.fbff.design` — f1 maximised (or fixed) over feedback and feedforward
  together, and the sequential design it is compared with;
* :mod:`~optimizer.fbff.moves` — the 12-move task and its RMS error per move;
* :mod:`~optimizer.fbff.pipeline` — the comparison of seed §4 as one pipeline (study and jobs);
* :mod:`~optimizer.fbff.refine` — machine-in-the-loop refinement of the feedforward;
* :mod:`~optimizer.fbff.figures` — seed Figs. 3-7 as PNGs.
"""
