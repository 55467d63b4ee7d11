memory:
  teacher: analytic
  analytic:
    safe_headway_s: 2.0
    min_gap_m: 5.0
    stop_distance_m: 12.0
    yield_distance_m: 25.0
    attention_distance_m: 40.0
    lane_half_width_m: 1.75
    vru_entry_horizon_s: 3.0
    side_clear_m: 10.0
    default_speed_limit_mps: 13.9
    cruise_fraction: 0.9
    slow_object_mps: 1.0
    reasoning: stepwise
  llm:
    base_url: http://127.0.0.1:8000/v1
    model: gpt-4o
    api_key_env: ''
    temperature: 0.0
    max_tokens: 512
    timeout_s: 60.0
    max_retries: 4
    backoff_s: 1.0
    backoff_max_s: 30.0
    concurrency: 4
    cache_dir: null
    actions:
    - AC
    - DC
    - LCL
    - LCR
    - IDLE
    - STOP
    on_disagreement: explain
    system_prompt: null
  import_path: null
  expert_labels: auto
  teacher_mode: decide
  policy:
    max_objects: 5
    cameras: null
    require_box_2d: false
    min_visibility: 0.1
    lane_half_width_m: 1.75
    adjacent_lane_m: 5.25
    path_distance_m: 50.0
    adjacent_distance_m: 25.0
    behind_m: 5.0
    ttc_s: 4.0
    collision_radius_m: 2.5
    control_distance_m: 60.0
    vru_distance_m: 25.0
    vru_lateral_m: 5.0
    stationary_speed_mps: 0.5
    keep_unlocated: true
    project_missing_boxes: true
  labels:
    prefer_source_label: true
    speed_horizon_s: 1.0
    min_horizon_s: 0.5
    stop_speed_mps: 0.5
    accel_mps2: 0.5
    decel_mps2: 0.5
    lane_change_horizon_s: 2.0
    lane_change_offset_m: 1.2
    max_lane_change_heading_deg: 15.0
    throttle_on: 0.3
  description_key: description
  stride: 1
  accident_horizon_s: 1.0
  seed: 0
  batch_size: 32
  workers: 1
  shard_size: 8
  skip_bad: false
  max_teacher_failure_share: 0.5
  overwrite: false
  fewshot:
    enabled: true
    k: 3
    key: auto
    tokens: null
    backend: auto
    batch_size: 64
    include_accidents: false
    pool_splits:
    - train
    layout: terse
    k_zero_share: 0.3
    one_per_episode: true
    min_class_share: 0.03
    same_scene_share: 0.2
  reflection:
    enabled: true
    m: 10
    hz: 1.0
    add_to_bank: true
    comfort_decel_mps2: 4.0
    margin_m: 2.0
    stop_distance_m: 8.0
    lane_half_width_m: 1.75
    follower_headway_s: 2.0
    max_brake_mps2: 6.0
    reasoning_key: reasoning
    decision_key: decision
    verify: replay
    replay_then: teacher
    replay_hold_s: 1.0
    replay_margin_s: 2.0
    replay_candidates:
    - DC
    - STOP
    - LCL
    - LCR
    - IDLE
  export_leapad: false
specs:
- name: sim
  source: native
  input: /tmp/s38/ref/sim
  cameras: null
  options: {}
  split:
    mode: fraction
    val_fraction: 0.3
    seed: 0
    train: []
    val: []
  spec_path: null
