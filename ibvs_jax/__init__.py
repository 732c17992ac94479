"""ibvs_jax: a differentiable JAX simulator of direct IBVS contour following.

A 2-DOF planar arm, a fixed (eye-to-hand) camera, a PH-quintic-spline contour
with a feed-rate interpolator, a tanh sliding-mode visual controller and a
depth observer, as one jitted dual-rate ``lax.scan`` that vmaps over noise
seeds and differentiates with ``jax.grad``::

    import jax, ibvs_jax as ij
    sc = ij.default_scenario()
    roll = ij.simulate(sc, jax.random.key(0))
    print(ij.evaluate(sc, roll).contour_rms)

Components are importable on their own: ``ibvs_jax.contour``,
``ph_spline``, ``feedrate``, ``interpolator``, ``camera``, ``observer``,
``controllers``, ``robot``, ``metrics``; gain tuning is ``ij.tune`` (module
``ibvs_jax.tuning``), curvature-scheduled gains and feed rate ``ibvs_jax.schedules``.
"""

__version__ = "0.1.0"


def _before_the_backend():
    from .runtime import install_malloc_trim, set_small_loop_option

    set_small_loop_option()  # XLA reads XLA_FLAGS once, when JAX starts its backend
    install_malloc_trim()


_before_the_backend()
del _before_the_backend

from . import camera, contour, controllers, feedrate, interpolator, metrics, observer, ph_spline, robot  # noqa: F401
from . import checks, schedules, tuning  # noqa: F401
from .batch import evaluate_checked, monte_carlo_checked, simulate_checked  # noqa: F401
from .batch import jit, loss, monte_carlo, seed_keys, sharded_value_and_grad  # noqa: F401
from .camera import CameraParams, NoiseParams, make_camera, make_noise  # noqa: F401
from .checks import (  # noqa: F401
    NonFiniteError,
    check_metrics,
    check_rollout,
    check_scenario,
)
from .controllers import CONTROLLERS, PIGains, SMCGains, make_pi_gains, make_smc_gains  # noqa: F401
from .metrics import Metrics, evaluate  # noqa: F401
from .observer import ObserverGains, make_observer_gains  # noqa: F401
from .robot import RobotParams, default_robot, make_robot  # noqa: F401
from .sim import (  # noqa: F401
    DEFAULTS,
    Calibration,
    FeedRate,
    Rollout,
    Scenario,
    default_scenario,
    make_calibration,
    make_scenario,
    simulate,
)
from .tuning import TuneResult, tune  # noqa: F401  (ij.tune is the function; the module is ibvs_jax.tuning)

#: The public names (SPEC §4): what ``from ibvs_jax import *`` gives, what the API reference's
#: top-level table lists, and what tests/test_docs.py requires a docstring for.
__all__ = [
    # components, importable on their own
    "camera", "contour", "controllers", "feedrate", "interpolator", "metrics", "observer", "ph_spline", "robot",
    "checks", "schedules", "tuning",
    # scenario
    "DEFAULTS", "Calibration", "FeedRate", "Scenario", "default_scenario", "make_calibration", "make_scenario",
    "CameraParams", "NoiseParams", "make_camera", "make_noise",
    "CONTROLLERS", "PIGains", "SMCGains", "make_pi_gains", "make_smc_gains",
    "ObserverGains", "make_observer_gains",
    "RobotParams", "default_robot", "make_robot",
    # running it
    "Rollout", "simulate", "Metrics", "evaluate",
    "jit", "loss", "monte_carlo", "seed_keys", "sharded_value_and_grad",
    "TuneResult", "tune",
    # checks
    "NonFiniteError", "check_metrics", "check_rollout", "check_scenario",
    "evaluate_checked", "monte_carlo_checked", "simulate_checked",
]

# The checked runners live with the batch runner: checks, which the loop itself calls, imports no
# runner (tests/test_imports.py). They keep their documented names in checks (docs/errors.md §3).
checks.simulate_checked = simulate_checked
checks.evaluate_checked = evaluate_checked
checks.monte_carlo_checked = monte_carlo_checked
