"""Tuning methods and the controller families a job tunes: the interface (:mod:`.method`), the
registry keyed by ``controller.family`` (:mod:`.registry`), one plan per family."""
