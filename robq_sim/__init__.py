"""robq-sim: robust quadratic output-feedback control under bounded, non-stochastic noise.

After Huang et al. 2022: an ellipsoidal set-membership filter and the Theorem-1 SDP
controller, with a fast exact backend, a MuJoCo arm, Rerun recordings and campaigns.
"""

from robq_sim.ellipsoid import Ellipsoid
from robq_sim.errors import RobqError
from robq_sim.estimation import SetMembershipFilter

__all__ = ["Ellipsoid", "RobqError", "SetMembershipFilter", "__version__"]
__version__ = "0.1.0"
