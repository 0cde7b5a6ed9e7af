"""robq-sim: robust quadratic output-feedback control under bounded, non-stochastic noise.

After Huang et al. 2022: an ellipsoidal set-membership filter and the Theorem-1 SDP
controller, with a fast exact backend, a MuJoCo arm, Rerun recordings and campaigns.

The names below are imported on first use (PEP 562), so that ``import robq_sim`` and the
command line's ``--help`` do not pay for numpy and scipy.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from robq_sim.errors import RobqError

if TYPE_CHECKING:
    from robq_sim.ellipsoid import Ellipsoid
    from robq_sim.estimation import SetMembershipFilter

__all__ = ["Ellipsoid", "RobqError", "SetMembershipFilter", "__version__"]
__version__ = "0.1.0"

#: public name -> module that defines it
_LAZY = {
    "Ellipsoid": "robq_sim.ellipsoid",
    "SetMembershipFilter": "robq_sim.estimation",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value  # later look-ups skip this hook
        return value
    raise AttributeError(f"module 'robq_sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
