# tsiamtpn-follow companion daemon: default configuration.
#
# Out of the box this runs the closed-loop simulator (camera.source: sim, mavlink.url: sim), so
# `companion run` works on a fresh machine. On a vehicle set camera.source and mavlink.url (see
# docs/deployment.md). Any option can be overridden on the command line:
#   companion run --config my.yaml camera.source=0 mavlink.url=/dev/ttyAMA0
# `companion options` lists every option with its default and meaning. Unknown options and bad
# values stop the daemon at start with a message naming the field.

camera:
  # 'sim' | camera index ('0') | /dev/videoN | video file | rtsp://... | http://... | 'gst:<pipeline>'
  # | a folder of images
  source: sim
  width_px: 1280          # requested capture size (0 = the source's own)
  height_px: 720
  fps: 30.0               # pacing of files/folders/simulator
  pace: realtime          # realtime (drop what the tracker misses) | lockstep (every frame; replays)
  loop: false             # restart files/folders at their end
  hfov_deg: 90.0          # horizontal field of view; the control camera model defaults to it
  mount_pitch_deg: -35.0  # camera pitch on its mount (negative = down)
  reconnect_initial_s: 0.5  # camera gone: first reopen wait, doubling ...
  reconnect_max_s: 8.0      # ... up to this

tracker:
  kind: tsiamtpn          # tsiamtpn (the network) | oracle (TEST/SIM ONLY: simulator ground truth)
  weights: default        # 'default' = tracker/weights/DEFAULT, or a .safetensors path
  preset: follow          # tracker preset (configs/tracker/*.yaml) or a YAML path
  backend: auto           # auto | torch | torch-bf16 | onnx | onnx-int8 | pixel
  threads: 2              # inference threads (2 beat 1 on the 2-core dev machines, BENCHMARKS.md)
  oracle_noise_px: 0.0    # oracle only: box corner noise (std, px)
  oracle_dropout: 0.0     # oracle only: probability of a "lost" frame
  oracle_seed: 0          # oracle only: random seed

# Bearing/range filter, follow law, limits and the lost-target supervisor: every key of
# control/config.py (`ControlConfig`), e.g. follow.follow_distance_m, supervisor.coast_time_s.
# control.camera defaults to camera.hfov_deg / mount_pitch_deg and the frame size.
control:
  follow:
    follow_distance_m: 10.0
    follow_height_m: 8.0

mavlink:
  backend: pymavlink      # pymavlink | mavsdk
  url: sim                # 'sim' (in-process fake autopilot) | udpin:127.0.0.1:14550 (behind mavlink-router; 0.0.0.0 only with signing) | udpout:HOST:PORT
                          # | tcp:HOST:PORT | /dev/ttyAMA0 (serial, see baud)
  baud: 921600
  sysid: 1                # our system id = the vehicle's
  compid: 191             # MAV_COMP_ID_ONBOARD_COMPUTER
  camera: true            # serve the MAVLink camera component (target selection from QGC / MP)
  camera_compid: 100      # 100..105 (QGC only listens there)
  operator_url: udpin:127.0.0.1:14590  # the `companion track|point|stop|status|snapshot` endpoint ('' = off)
  autopilot: auto         # auto (from heartbeat) | ardupilot | px4
  request_mode: true      # switch to GUIDED/OFFBOARD on target selection (false: the pilot switches)
  setpoint_rate_hz: 20.0
  setpoint_timeout_s: 0.3 # older control output -> zero velocity
  heartbeat_timeout_s: 2.0  # vehicle silent this long = link lost -> zero velocity, stop commanding
  wait_heartbeat_s: 30.0
  px4_prestream_s: 1.0    # PX4: stream zeros this long before asking for OFFBOARD
  stop_burst_s: 0.5       # zero setpoints sent this long whenever we stop commanding
  video_uri: ""           # announced to the GCS in VIDEO_STREAM_INFORMATION ("" = none)
  max_horizontal_m_s: 10.0  # last-line clamps on anything sent
  max_vertical_m_s: 2.0
  max_yaw_rate_deg_s: 90.0
  status_rate_hz: 0.0     # CAMERA_TRACKING_IMAGE_STATUS before a GCS asks (0 = only when asked)

output:
  dir: runs/daemon        # one folder per vehicle run under it, `latest` links the newest
  keep_runs: 20           # older run folders are deleted
  keep_mb: 4000.0         # and the oldest while all, this run's too, hold more (0 = no limit)
  jsonl: true             # frames.jsonl, one line per frame
  video: false            # annotated.avi
  tlog: true              # telemetry.tlog (MAVLink in and out)

daemon:
  frame_timeout_s: 0.5    # camera silent this long -> the control law gets no observation
  duration_s: 0.0         # stop after this long (0 = until SIGINT/SIGTERM)
  auto_select: true       # simulator only (ignored with a real camera): select the target at start

# Who may command the drone (RELIABILITY.md): track/stop only from these GCS system ids; with a
# signing key every command must be MAVLink 2 signed with it, and everything we send is signed.
security:
  gcs_sysids: [255]       # QGC / Mission Planner / the companion CLI default to 255
  signing_key_file: ""    # 32-byte key, mode 0600 ('' = signing off)
  unsigned_vehicle_telemetry: false  # signing on: also accept unsigned telemetry (autopilot not signing)
