"""An independent vessel for the FMI tests: a linear mass–damper per DOF (m ν̇ = τ − d ν, η̇ = ν in the body
frame, no rotation), stepped exactly for a constant τ over the step. Its names follow shipsync's rule, so
it plugs in as plant-supply without a map; FAIL_AT > 0 makes doStep fail at that step, NAN_AT > 0 makes
its north position NaN from that step on."""

import math

from pythonfmu import Fmi2Causality, Fmi2Slave, Real

M = (6.0e6, 8.0e6, 4.0e9)
D = (1.0e5, 2.0e5, 1.0e8)
FAIL_AT = 0
NAN_AT = 0
ETA0 = (-45.0, 30.0, 0.0)


class MassDamper(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.tau = [0.0, 0.0, 0.0]
        self.eta = list(ETA0)
        self.nu = [0.0, 0.0, 0.0]
        self.n = 0
        for i, c in enumerate(("x", "y", "yaw")):
            self.register_variable(Real(f"cmd_supply.tau.{c}", causality=Fmi2Causality.input,
                                        getter=lambda i=i: self.tau[i],
                                        setter=lambda v, i=i: self.tau.__setitem__(i, v)), nested=False)
        for name, vec in (("eta", self.eta), ("nu", self.nu)):
            for i, c in enumerate(("x", "y", "yaw")):
                self.register_variable(Real(f"state_supply.{name}.{c}", causality=Fmi2Causality.output,
                                            getter=lambda vec=vec, i=i: vec[i]), nested=False)

    def do_step(self, current_time, step_size):
        self.n += 1
        if FAIL_AT and self.n >= FAIL_AT:
            raise RuntimeError("thruster model diverged")
        for i in range(3):
            a = D[i] / M[i]
            e = math.exp(-a * step_size)
            v_inf = self.tau[i] / D[i]
            v0 = self.nu[i]
            self.eta[i] += v_inf * step_size + (v0 - v_inf) * (1.0 - e) / a
            self.nu[i] = v_inf + (v0 - v_inf) * e
        if NAN_AT and self.n >= NAN_AT:
            self.eta[0] = math.nan
        return True
