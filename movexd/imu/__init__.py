"""IMU driver for the LORD MicroStrain 3DM-CX5-25 (MIP over serial), phi estimation, simulator.

Public API for the daemon:
  ImuSession.open(port, baud, rate_hz, filter_fields, imu_fields, target_baud, timeout_s, retries)
  session.start_reader() -> ImuReader: latest() -> ImuSample | None, age_ns(), counters()
  session.cycle_reader() -> ImuReader, no thread: fileno(), read_available() -> new samples,
      .state (ImuState, overwritten in place)
  MountingCalibration.from_axes(...).refined_by_standing(samples)
  phi_and_rate(sample, calibration) -> (phi, dphi); sample.invalid_reason() -> str | None
"""

from .attitude import CalibrationError, MountingCalibration, phi_and_rate
from .errors import ImuConfigError, ImuError, ImuNackError, ImuTimeoutError
from .layout import ImuState, PacketLayout
from .reader import ImuReader, ReaderCounters
from .sample import ImuSample
from .session import DEFAULT_FILTER_FIELDS, FdTransport, ImuSession, StreamPlan, plan_streams

__all__ = [
    "CalibrationError",
    "DEFAULT_FILTER_FIELDS",
    "FdTransport",
    "ImuConfigError",
    "ImuError",
    "ImuNackError",
    "ImuReader",
    "ImuSample",
    "ImuSession",
    "ImuState",
    "ImuTimeoutError",
    "MountingCalibration",
    "PacketLayout",
    "ReaderCounters",
    "StreamPlan",
    "phi_and_rate",
    "plan_streams",
]
