"""Tuning defaults of the HIGS family that outlive one study: measured, kept import-light so
that the job spec can name them without loading numpy or scipy."""

#: ESC-HIGS tunes for 0.9 e_b and is validated at e_b. Tuned for e_b itself, its loops end on
#: the bound's edge (the lag's slow tail grazes it) and one validation in four jumped (7.83 ms
#: in the tuning window, 10.6 ms validated, wb-ref seed 2); for 0.9 e_b three seeds validated
#: at 7.91-8.01 ms. The linear PID's best target is e_b itself: for 0.9 e_b it validates at
#: 12.6 ms (it must wait out the base-frame oscillation), so ESC-linear keeps e_b (measured).
HIGS_TUNING_BOUND_RATIO = 0.9
