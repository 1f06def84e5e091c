# movexd configuration for the real Movex hip exoskeleton (Raspberry Pi 3B+ + STM32F405 + 3DM-CX5-25).
# Installed as /etc/movexd/movexd.yaml. Validate after every edit:  movexd check-config PATH
# Every key is optional; the value shown is the default unless marked otherwise. Unknown keys
# are errors (a typo must not silently fall back to a default). Units: SI (rad, rad/s, N·m, s)
# unless the key names another unit (_ms, _hz, _percent, _mb, _kg).

link:
  kind: can                  # can | uart: how the Pi talks to the STM32 motor board
  can:
    interface: socketcan     # python-can interface: socketcan (real), virtual (in-process), slcan
    channel: can0            # set up at 1 Mbit/s by systemd-networkd
    bitrate: 1000000         # 125000 | 250000 | 500000 | 1000000
  uart:
    port: /dev/ttyAMA0       # the PL011 UART (not the mini UART: its baud follows the core clock)
    baud: 1000000            # 9600 .. 4000000
  command_timeout_ms: 20     # 5..50: the MCU zeroes torque and latches if commands stop this long

imu:
  enabled: true              # false: no IMU; mode phi is then refused, wop still works
  port: /dev/movex-imu       # named by the shipped udev rule
  baud: 921600               # 9600 | 19200 | 115200 | 230400 | 460800 | 921600 (sensor default 115200)
  rate_hz: 500               # 50..500 (the filter's base rate is 500 Hz)
  mounting:                  # signed sensor axes (+x|-x|+y|-y|+z|-z) seen with the subject upright;
    forward: +x              #   must be right-handed (forward x right = distal). `movexctl
    right: +y                #   calibrate` refines this with the subject standing still and
    distal: +z               #   stores the result in calibration.file
  stale_ms: 10.0             # 1..100: an IMU sample older than this is a fault in mode phi

loop:
  rate_hz: 500               # 100..1000 control rate (1 kHz wants PREEMPT_RT and an isolated core)
  overrun_fault_count: 5     # 1..1000: this many late cycles within twice as many are a fault
  cpu: null                  # null: no pinning; or the CPU number to pin the daemon to (e.g. 3)
  sched_fifo_priority: 80    # null: SCHED_OTHER; or 1..99. Used only when permitted; status says
  mlockall: true             # lock memory so the tick never page-faults (needs LimitMEMLOCK)
  spin_us: 0                 # 0..400: wake early and spin to each deadline (exact wakes, costs
                             # spin/period of a core); measure on the Pi with `make bench`

estimation:
  theta_velocity_source: mcu       # mcu | host. mcu: the board's count difference on its own clock
                                   # (measured RMS error 0.015 rad/s vs 0.071 for host with 150 µs
                                   # link jitter, see docs/daemon.md); host: see below
  theta_velocity_cutoff_hz: 40.0   # 1..rate/4: low-pass cut-off on the encoder finite difference
                                   # (lower: less noise, more lag; see movexd/estimation.py)

limits:                      # applied in one place (movexd/safety.py), after the controller
  torque_limit_nm: 10.0      # 0..12.8: per-joint |tau| (vector saturation); 12.8 N·m is the
                             # actuator's continuous rating and can never be exceeded
  slew_nm_per_s: 200.0       # 1..5000: largest rate of change of the commanded torque
  loa_max_percent: 60        # 0..100: the largest LOA anyone may set (movexctl loa is refused above)
  theta_min_rad: -0.70       # hip range of motion (extension negative); outside it is a fault
  theta_max_rad: 2.10
  phi_min_rad: -1.00         # global right-thigh angle range; outside it is a fault (mode phi)
  phi_max_rad: 2.20
  max_velocity_rad_s: 12.0   # 0.5..50: faster (an encoder jump) is a fault
  stale_joint_ms: 10.0       # 1..100, at least two periods: older joint state is a fault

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
passivity:                   # the energy tank (movexd/passivity.py, docs/controller.md "Energy tank")
  tank_capacity_j: 40.0      # 0.1..1000 J, both hips: the most energy the parts of the command
                             # without a passivity proof (leak terms, saturation, slew, LOA/mode
                             # ramps) may deliver beyond what they take back. Full at arming;
                             # refilled only by energy taken out of the wearer
  fade_start_percent: 50     # 1..100: below this level the leak terms' share fades (smoothly)
  reserve_percent: 10        # 0..fade_start: at and below this level the leak share is zero; an
                             # empty tank while the command still injects is a `passivity` fault

ramps:                       # the wearer never feels a step
  loa_rate_percent_per_s: 20 # 1..100: LOA follows its set point at this rate (0 -> 60 % in 3 s)
  mode_crossfade_s: 1.0      # 0.05..10: a mode change cross-fades the controller outputs this long
  stop_fade_s: 0.25          # 0.01..0.3: disarm / SIGTERM fade to zero torque

subject:
  body_mass_kg: 75.0         # 20..150 (tau = LOA x body mass x u)
  loa_percent: 0             # 0..loa_max_percent: initial LOA set point
  mode: off                  # must be off: the daemon always starts disarmed
  unworn: false              # true only while nobody wears the device: allows
                             #   `movexctl test-torque` (docs/operating.md section 10)

controllers:                 # relative paths are relative to this file's directory
  wop: controllers/wop.yaml
  phi: controllers/phi.yaml

control:
  socket: /run/movexd/control.sock   # movexctl talks here (mode 0660)
  group: movex                       # members of this group (and root) may control the daemon

telemetry:
  dir: /var/lib/movexd/telemetry     # one msgpack record per tick
  rotate_mb: 64              # 1..4096: start a new file past this size
  buffer_records: 4096       # 64..1000000 between the loop and the writer; overflow is counted
  max_total_mb: 4096         # null: no cap; else >= rotate_mb. The directory's telemetry files
                             # may take this much: the oldest are removed first (never the
                             # file being written), each removal logged. ~135 MB/h at 500 Hz

lsl:                         # Lab Streaming Layer outlet (LabRecorder, with EMG and mocap);
  enabled: false             #   needs pylsl (pip install 'movexd[lsl]'); see docs/operating.md
  stream_name: movexd        # the name LabRecorder lists; type "Exoskeleton", one channel per
                             #   numeric tick field; timestamps on LSL's clock (CLOCK_MONOTONIC)
  markers: true              # also a "Markers" outlet with every operator event as text

sync_pulse:                  # a TTL sync pulse for equipment with a trigger input (EMG, mocap)
  enabled: false             #   needs the gpiod binding (python3-libgpiod or pip gpiod)
  chip: /dev/gpiochip0       # the Pi's header GPIOs
  line: 17                   # 0..511, BCM numbering: GPIO17 is header pin 11 (ground: pin 9)
  interval_s: 1.0            # 0.1..10: one edge per interval (a square wave, period twice
                             #   that); every edge is recorded in telemetry with its UTC
  active_low: false          # true: inverted output

log:
  level: info                # debug | info | warning | error
  format: console            # console (key=value) | json (one object a line); under systemd
                             # each line carries its priority (journalctl -p err shows faults)

calibration:
  file: /var/lib/movexd/calibration.json   # written by `movexctl calibrate`; read at start
