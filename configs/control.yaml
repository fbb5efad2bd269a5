# Defaults of the `control:` section (control/config.py documents every option; values here must
# match the dataclass defaults, tests/control/test_config.py checks). Angles in degrees.
# The daemon may also pass its `camera:` section; control.camera overrides it key by key.
control:
  camera:
    width_px: 1280  # calibrated image width in pixels [1, 16384]
    height_px: 720  # calibrated image height in pixels [1, 16384]
    fx_px: null  # focal length x in pixels (None = from hfov_deg) [1.0, 1000000.0]
    fy_px: null  # focal length y in pixels (None = fx_px or from vfov_deg) [1.0, 1000000.0]
    cx_px: null  # principal point x in pixels (None = width/2) [-100000.0, 100000.0]
    cy_px: null  # principal point y in pixels (None = height/2) [-100000.0, 100000.0]
    dist_coeffs: []  # OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]); [] = none
    hfov_deg: 90.0  # horizontal field of view, used when fx_px is None [1.0, 170.0]
    vfov_deg: null  # vertical field of view (None = square pixels) [1.0, 170.0]
    mount_roll_deg: 0.0  # camera mount roll relative to the body [-180.0, 180.0]
    mount_pitch_deg: -35.0  # camera mount pitch relative to the body (negative = looking down) [-90.0, 90.0]
    mount_yaw_deg: 0.0  # camera mount yaw relative to the nose (positive = right) [-180.0, 180.0]
    capture_latency_s: 0.05  # exposure-to-timestamp latency: attitude is taken at t_capture_s minus this [0.0, 1.0]
  attitude:
    history_s: 2.0  # how much attitude history is kept [0.1, 30.0]
    max_extrapolation_s: 0.1  # an exposure time this far outside the history still uses the nearest sample [0.0, 1.0]
    max_gap_s: 0.5  # two attitude samples further apart than this are not interpolated [0.01, 5.0]
  filter:
    angle_sigma_deg: 0.5  # azimuth/elevation measurement noise at confidence 1 (std) [0.001, 30.0]
    angle_accel_sigma_deg_s2: 20.0  # process noise: angular acceleration (std) of azimuth and elevation [0.001, 1000.0]
    range_accel_sigma_m_s2: 3.0  # process noise: the target's acceleration along the line of sight (std) [0.001, 100.0]
    initial_rate_sigma_deg_s: 30.0  # initial angular-rate uncertainty (std) [0.01, 1000.0]
    initial_target_speed_sigma_m_s: 5.0  # initial uncertainty (std) of the target's speed along the line of sight [0.01, 100.0]
    min_confidence_scale: 0.1  # measurement noise is divided by max(confidence, this) [0.01, 1.0]
    gate_sigma: 4.0  # innovation gate: a measurement more than this many sigmas (Mahalanobis) away is rejected [1.0, 100.0]
    reset_after_rejections: 8  # this many rejected but confident measurements in a row restart the filter on the newest [1, 1000]
  range:
    default_class: person  # target class when the observation names none
    # known sizes per class: {name: {axis, size_m, depth_m, size_rel_sigma}}
    targets:
      person: {axis: height, size_m: 1.7, depth_m: 0.4, size_rel_sigma: 0.1}
      car: {axis: width, size_m: 1.8, depth_m: 4.5, size_rel_sigma: 0.15}
    box_sigma_px: 2.0  # box edge noise (std) in pixels [0.0, 100.0]
    height_sigma_m: 0.3  # height-above-ground noise (std) [0.0, 100.0]
    ground_rel_sigma: 0.05  # flat-ground model error (std / range): slopes, target's own height [0.0, 1.0]
    min_depression_deg: 3.0  # the ground intersection is only used this far below the horizon [0.1, 89.0]
    max_range_m: 200.0  # range estimates beyond this are discarded [1.0, 10000.0]
    agreement_sigma: 3.0  # ground and size ranges further apart than this many combined sigmas disagree [0.5, 100.0]
    prefer_on_disagreement: filter  # on disagreement use the estimate closer to the filter ('filter'), or always one (filter | ground | size)
  follow:
    follow_distance_m: 10.0  # desired horizontal distance to the target [1.0, 200.0]
    follow_height_m: 8.0  # desired height above ground [1.0, 500.0]
    min_height_m: 3.0  # hard floor: never descend below this height above ground [0.5, 500.0]
    floor_climb_m_s: 0.5  # climb speed commanded while below the floor [0.05, 10.0]
    yaw_gain_per_s: 2.0  # yaw rate per rad of azimuth error [0.0, 20.0]
    yaw_rate_ff_gain: 1.0  # share of the filtered azimuth rate fed forward [0.0, 2.0]
    yaw_deadband_deg: 0.5  # azimuth error ignored by the proportional term [0.0, 30.0]
    range_gain_per_s: 1.2  # forward speed per metre of range error [0.0, 20.0]
    range_deadband_m: 0.2  # range error ignored by the proportional term [0.0, 50.0]
    velocity_ff_gain: 1.0  # share of the target's estimated velocity along the line of sight fed forward [0.0, 2.0]
    lateral_ff_gain: 0.0  # share of the target's velocity across the line of sight fed forward (0 = yaw only) [0.0, 2.0]
    follow_angle_deg: null  # keep this angle from the target's course (180 = behind, clockwise); None = any [-180.0, 180.0]
    follow_angle_gain_per_s: 0.3  # sideways speed per rad of follow-angle error per metre of range [0.0, 10.0]
    follow_angle_min_speed_m_s: 1.0  # the target's course is only trusted above this speed [0.0, 50.0]
    height_gain_per_s: 0.8  # vertical speed per metre of height error [0.0, 20.0]
    height_deadband_m: 0.2  # height error ignored [0.0, 50.0]
    max_horizontal_speed_m_s: 10.0  # limit on the horizontal speed (vector norm) [0.0, 50.0]
    max_climb_m_s: 2.0  # limit on the upward speed [0.0, 20.0]
    max_descent_m_s: 1.5  # limit on the downward speed [0.0, 20.0]
    max_yaw_rate_deg_s: 60.0  # limit on the yaw rate [0.0, 720.0]
    max_horizontal_accel_m_s2: 4.0  # limit on the horizontal acceleration (norm) [0.01, 50.0]
    max_vertical_accel_m_s2: 2.0  # limit on the vertical acceleration [0.01, 50.0]
    max_yaw_accel_deg_s2: 180.0  # limit on the yaw acceleration [0.1, 10000.0]
    max_horizontal_jerk_m_s3: 8.0  # limit on the horizontal jerk (norm) [0.01, 1000.0]
    max_vertical_jerk_m_s3: 5.0  # limit on the vertical jerk [0.01, 1000.0]
    max_yaw_jerk_deg_s3: 1000.0  # limit on the yaw jerk [0.1, 100000.0]
    max_tick_s: 0.5  # a gap between ticks longer than this restarts the limiters from the last output [0.01, 10.0]
  supervisor:
    min_confidence: 0.3  # frames below this confidence count as missing [0.0, 1.0]
    reacquire_confidence: 0.6  # confidence needed by the re-acquire frames [0.0, 1.0]
    reacquire_frames: 5  # consecutive confident frames needed to (re-)acquire [1, 1000]
    loss_timeout_s: 0.3  # no good frame for this long while TRACKING starts COASTING [0.01, 10.0]
    coast_time_s: 1.5  # COASTING lasts this long after the last good frame, then HOLD [0.0, 30.0]
    give_up_time_s: 10.0  # HOLD turns into GIVE_UP this long after the last good frame [0.1, 3600.0]
    give_up_needs_confirm: true  # after GIVE_UP only an operator confirm re-acquires
    max_observation_age_s: 0.5  # observations captured longer ago than this are stale and ignored [0.01, 10.0]
    max_state_age_s: 0.5  # vehicle state older than this is unsafe [0.01, 10.0]
    max_future_s: 0.05  # timestamps this far after now_s are accepted (clock jitter) [0.0, 1.0]
