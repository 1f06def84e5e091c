# movexd configuration for the simulators (`movexd --sim --config config/sim.yaml`), usable from a
# source checkout without root. Same keys as config/movexd.yaml (see the comments there).
# Relative paths are relative to this file's directory (config/).

link:
  kind: can
  can:
    interface: virtual       # python-can's in-process bus; the simulated STM32 listens on it
    channel: movex-sim
    bitrate: 1000000
  command_timeout_ms: 50         # this shared VM stalls ~21 ms at times; the Pi keeps 20

imu:
  enabled: true
  port: sim                  # `movexd --sim` serves a simulated IMU on a pty and opens that
  baud: 921600
  rate_hz: 500
  stale_ms: 30.0             # the in-process simulators share 2 busy vCPUs; the Pi keeps 10

loop:
  rate_hz: 500
  overrun_fault_count: 5
  cpu: null
  sched_fifo_priority: 80    # granted only when permitted (root / CAP_SYS_NICE); works without
  mlockall: false            # unprivileged users usually have a small RLIMIT_MEMLOCK
  spin_us: 150              # wake 150 µs early and spin to the deadline: exact, warm wakes

limits:
  torque_limit_nm: 10.0
  slew_nm_per_s: 200.0
  loa_max_percent: 60
  stale_joint_ms: 30.0       # see imu.stale_ms: sim threads can lag on a loaded VM

plausibility:                # sensors that talk but no longer measure (movexd/plausibility.py);
                             # judged while armed, each a latched fault (docs/daemon.md)
  freeze_ms: 150             # 20..2000: a hip position repeated bit-for-bit this long ...
  motion_rad: 0.08           # 0.01..1: ... while the other hip or phi moved this much: frozen
  rate_window_ms: 40         # 10..500: the velocity integrated over this window must match ...
  rate_tolerance_rad: 0.03   # 0.005..0.5: ... the position change within this + 25 % of it
  imu_repeat_samples: 5      # 2..100: IMU samples in a row with identical attitude and rate
  psi_min_rad: -1.75         # pelvis angle phi - theta_r, 0 at the standing calibration
  psi_max_rad: 0.80          #   (trunk forward negative): outside these the IMU and hip disagree
  psi_rate_max_rad_s: 3.0    # 0.5..20: |dphi - dtheta_r| beyond this ...
  psi_rate_samples: 3        # ... for this many IMU samples running: they disagree
passivity:                   # the energy tank (see config/movexd.yaml)
  tank_capacity_j: 40.0
  fade_start_percent: 50
  reserve_percent: 10

ramps:
  loa_rate_percent_per_s: 20
  mode_crossfade_s: 1.0
  stop_fade_s: 0.25

subject:
  body_mass_kg: 75.0
  loa_percent: 35            # the paper's LOA for the PHI controller
  mode: off
  unworn: true               # the simulated device: `movexctl test-torque` may be tried

controllers:
  wop: controllers/wop.yaml
  phi: controllers/phi.yaml

control:
  socket: ../.run/control.sock       # not /run: usable without root
  group: movex

telemetry:
  dir: ../.run/telemetry
  rotate_mb: 64
  buffer_records: 4096
  max_total_mb: 2048

lsl:
  enabled: false             # true streams the simulated session to LSL (needs pylsl)
  stream_name: movexd-sim
  markers: true

sync_pulse:
  enabled: false             # no GPIO on a development machine
  chip: /dev/gpiochip0
  line: 17
  interval_s: 1.0
  active_low: false

log:
  level: info
  format: console

calibration:
  file: ../.run/calibration.json
