"""The floor of an FMU-backed step through pythonfmu: a slave whose every call does nothing, one Real and one
Integer each way. Five FMI calls into it (fmi2SetReal, fmi2SetInteger, fmi2DoStep, fmi2GetReal,
fmi2GetInteger, what shipsync's node makes per tick) cost what pythonfmu's native wrapper and ctypes take
before any model runs (benchmarks/bench_fmi.py)."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Integer, Real
from pythonfmu.enums import Fmi2Variability


class Bare(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.x = self.y = 0.0
        self.i = self.j = 0
        self.register_variable(Real("x", causality=Fmi2Causality.input))
        self.register_variable(Integer("i", causality=Fmi2Causality.input, variability=Fmi2Variability.discrete))
        self.register_variable(Real("y", causality=Fmi2Causality.output))
        self.register_variable(Integer("j", causality=Fmi2Causality.output, variability=Fmi2Variability.discrete))

    def set_real(self, vrs, values):
        pass

    def set_integer(self, vrs, values):
        pass

    def get_real(self, vrs):
        return [0.0]

    def get_integer(self, vrs):
        return [0]

    def do_step(self, current_time, step_size):
        return True
