"""Which spring and damper loads the plant step can carry: checked before a simulation, and before a simulated run.

The load simulator's spring and damper follow the flap; the kernel holds their torque over each plant
step rather than inside RK4, which stays stable for |λ·h| up to about 1. A plain check on the profile
and the simulated hardware, without the kernels, so that ``bench run`` makes it before its devices'
process has loaded them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .errors import ParameterError

if TYPE_CHECKING:
    from profiles.model import Profile

    from .params import SimParams

LOAD_STEP_STABLE = 1.0  # |λ·h| for a spring or damper load, held over each plant step rather than inside RK4


def check_load_step(profile: Profile, params: SimParams) -> None:
    """Refuse a spring or damper load too stiff for the plant step: it would make the simulation diverge."""
    p = profile.load.params
    rate = 0.0
    if profile.load.kind == "spring":
        rate = math.sqrt(abs(p["stiffness_nm_per_rad"]) / params.j_flap_kgm2)
    elif profile.load.kind == "damper":
        rate = p["damping_nms_per_rad"] / params.j_flap_kgm2
    if rate * params.plant_step_s > LOAD_STEP_STABLE:
        raise ParameterError(
            f"the {profile.load.kind} load is too stiff for the plant step {params.plant_step_s * 1e6:.3g} µs on a flap"
            f" of {params.j_flap_kgm2:g} kg·m² (|λ|·h = {rate * params.plant_step_s:.3g} > {LOAD_STEP_STABLE});"
            f" raise substeps or current_loop_hz, or soften the load"
        )
