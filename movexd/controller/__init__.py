"""Energy-shaping hip controller: basis library, controller files, compiled evaluator.

Daemon API:
    spec = load_controller(path)        # validated ControllerSpec; ControllerFileError otherwise
    spec.needs_imu                      # bool: does it use phi/dphi?
    evaluate = spec.compile()           # built once
    u_l, u_r = evaluate(theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi)   # N*m/kg, flexion +
"""

from movexd.controller.compile import Evaluator, build_evaluator
from movexd.controller.files import (
    ControllerFileError,
    ControllerSpec,
    load_controller,
    save_controller,
)

__all__ = [
    "ControllerFileError",
    "ControllerSpec",
    "Evaluator",
    "build_evaluator",
    "load_controller",
    "save_controller",
]
