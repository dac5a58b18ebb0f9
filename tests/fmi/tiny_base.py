"""pythonfmu 0.7.0's multi-instance bug, reduced: a slave class with its methods here, and an FMU script that
only subclasses it (a class body with no functions of its own, as shipsync's exported FMUs have)."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class TinyBase(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.y = 1.0
        self.register_variable(Real("y", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        return True
