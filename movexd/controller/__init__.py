"""Energy-shaping hip controller: basis library, controller files, compiled evaluator.

Daemon API:
    spec = load_controller(path)        # validated ControllerSpec; ControllerFileError otherwise
    spec.needs_imu                      # bool: does it use phi/dphi?
    evaluate = spec.compile()           # built once
    u_l, u_r, leak_l, leak_r, diss_l, diss_r, storage = evaluate(
        theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi)   # N*m/kg, flexion +; compile.OUTPUTS
"""

from movexd.controller.compile import OUTPUTS, Evaluator, build_evaluator
from movexd.controller.files import (
    ControllerFileError,
    ControllerSpec,
    load_controller,
    save_controller,
)

__all__ = [
    "OUTPUTS",
    "ControllerFileError",
    "ControllerSpec",
    "Evaluator",
    "build_evaluator",
    "load_controller",
    "save_controller",
]
