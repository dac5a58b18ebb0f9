"""Classical RK4 unrolled into straight-line code, for the hot kernels of the plant and the observer.

A right-hand side is written once, as the source of one *stage*: it reads the state under the names the
kernel chooses and assigns the derivative to ``K0 … K{n-1}``. :func:`unroll` writes the four stages one
after the other with the increments of classical RK4,

.. math:: k_1 = f(x),\\; k_2 = f(x + \\tfrac h2 k_1),\\; k_3 = f(x + \\tfrac h2 k_2),\\; k_4 = f(x + h k_3),
   \\quad x^+ = x + \\tfrac h6 (k_1 + 2k_2 + 2k_3 + k_4)

in exactly the operations of the tuple form (``x_i + (h/2)·k_i`` for a stage's state and
:func:`shipsync.ship.plant.rk4_update` for the result), so an unrolled kernel computes the bits of the
loop it replaces, which tests check. What it saves is the interpreter's overhead between the float
operations (calls, tuples built and indexed between the stages): about a quarter of a plant or
observer step.
"""

from __future__ import annotations

import re
import textwrap
from collections.abc import Callable, Mapping, Sequence
from typing import Any

_K = re.compile(r"\bK(\d+)\b")


def unroll(stage: str, state: Sequence[str]) -> str:
    """The four stages and the update as source lines (no indent): the state comes in as ``x0 … x{n-1}``,
    ``h`` is half the step and ``dt`` the step; the new state goes out as ``y0 … y{n-1}``."""
    n = len(state)
    stage = textwrap.dedent(stage).strip("\n")
    out: list[str] = []
    for j in range(1, 5):
        if j == 1:
            inc = [f"x{i}" for i in range(n)]
        else:
            step = "dt" if j == 4 else "h"
            inc = [f"x{i} + {step} * k{j - 1}_{i}" for i in range(n)]
        out += [f"{name} = {expr}" for name, expr in zip(state, inc, strict=True)]  # no tuple built
        out.append(_K.sub(lambda m, j=j: f"k{j}_{m.group(1)}", stage))  # type: ignore[misc]
    out.append("w = dt / 6.0")
    out += [f"y{i} = x{i} + w * (k1_{i} + 2.0 * k2_{i} + 2.0 * k3_{i} + k4_{i})" for i in range(n)]
    return "\n".join(out)


def build(name: str, source: str, constants: Mapping[str, Any]) -> Callable[..., Any]:
    """Compile ``def name(...)`` from ``source`` with ``constants`` bound as closure variables (read as
    fast as locals), and return it. The source is our own kernels', never input."""
    scope: dict[str, Any] = {}
    body = textwrap.indent(textwrap.dedent(source).strip("\n"), "    ")
    exec(f"def _make({', '.join(constants)}):\n{body}\n    return {name}\n", scope)
    kernel = scope["_make"](**constants)
    kernel.recipe = (name, source, dict(constants))  # to rebuild it: a compiled closure does not pickle
    return kernel
