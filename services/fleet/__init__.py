"""Fleet jobs: one ordinary job per axis of many machines, run concurrently with a bound, plus a
fleet record with progress and a report (individual ESC vs one common design vs FBA)."""
