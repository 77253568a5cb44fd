# What the paper states (Sec. IV-A), with what it leaves open filled from the reference
# (docs/model.md lists every difference).
name: paper
description: >-
  The paper's text: 45 vehicles and arrivals every 8 s in warm-up; 65 vehicles with compute-heavy
  tasks in phase 1; half the servers degraded by 50-70 % and arrivals +20 % in phase 2; capacity
  restored with lightweight tasks in phase 3. Open points (speed factors, phase-3 vehicle count and
  multipliers, task templates, network, agent) come from the reference; its bugs are not reproduced.
step_s: 0.5
channel: {tx_power_dbm: 30.0, noise_power_w: 1.0e-13, path_loss_exponent: 4.0, bandwidth_hz: 1.0e6, reference_distance_m: 1.0}
servers:
  - {x: 250, y: 250, rate_hz: 2.0e+09}   # server0
  - {x: 750, y: 250, rate_hz: 2.0e+09}   # server1
  - {x: 1250, y: 250, rate_hz: 2.0e+09}   # server2
  - {x: 1750, y: 250, rate_hz: 2.0e+09}   # server3
  - {x: 250, y: 750, rate_hz: 3.5e+09}   # server4
  - {x: 750, y: 750, rate_hz: 3.5e+09}   # server5
  - {x: 1250, y: 750, rate_hz: 3.5e+09}   # server6
  - {x: 1750, y: 750, rate_hz: 3.5e+09}   # server7
  - {x: 250, y: 1250, rate_hz: 3.5e+09}   # server8
  - {x: 750, y: 1250, rate_hz: 3.5e+09}   # server9
  - {x: 1250, y: 1250, rate_hz: 3.5e+09}   # server10
  - {x: 1750, y: 1250, rate_hz: 3.5e+09}   # server11
  - {x: 250, y: 1750, rate_hz: 2.5e+09}   # server12
  - {x: 750, y: 1750, rate_hz: 2.5e+09}   # server13
  - {x: 1250, y: 1750, rate_hz: 2.5e+09}   # server14
  - {x: 1750, y: 1750, rate_hz: 2.5e+09}   # server15
vehicles: {local_rate_min_hz: 0.8e9, local_rate_max_hz: 1.2e9, newcomer_init: cold}
tasks:
  templates:
    - {name: offload_medium, demand_mean: 7.0e9, demand_std: 4.0e8, data_mean: 8.0e5, data_std: 2.0e5}
    - {name: boundary_A, demand_mean: 5.0e9, demand_std: 1.0e9, data_mean: 8.0e6, data_std: 2.0e6}
    - {name: boundary_B, demand_mean: 6.2e9, demand_std: 1.5e8, data_mean: 7.5e6, data_std: 1.0e6}
    - {name: boundary_C, demand_mean: 4.0e9, demand_std: 1.0e9, data_mean: 6.0e6, data_std: 1.0e6}
    - {name: light_local, demand_mean: 1.0e9, demand_std: 2.0e8, data_mean: 1.0e7, data_std: 2.0e6}
    - {name: navigation, demand_mean: 1.0e10, demand_std: 2.0e9, data_mean: 5.0e5, data_std: 1.0e5}
  demand_floor: 1.0e5
  data_floor: 1.0e3
  first_task_mean_s: null
  arrival_clock: exact
phases:
  - {name: warmup, start_s: 0, end_s: 500, vehicles: 45, arrival_mean_s: 8.0, weights: [2, 2, 2, 2, 7, 8],
     twin_triggers: false}
  - {name: phase1, start_s: 500, end_s: 1500, vehicles: 65, arrival_mean_s: 8.0, weights: [1, 1, 2, 3, 3, 10],
     speed_factor: 0.7}
  - name: phase2
    start_s: 1500
    end_s: 2500
    vehicles: 65
    arrival_mean_s: 6.666666666666667
    weights: [2, 3, 3, 3, 4, 6]
    speed_factor: 0.85
    # the eight non-high-tier servers lose 50-70 % of their rate
    server_rates_hz: {0: 1.0e9, 1: 0.9e9, 2: 0.8e9, 3: 0.7e9, 12: 0.75e9, 13: 0.875e9, 14: 1.0e9, 15: 1.25e9}
  - {name: phase3, start_s: 2500, end_s: 3500, vehicles: 55, arrival_mean_s: 8.0, weights: [1, 2, 2, 3, 10, 3],
     speed_factor: 1.0, demand_multiplier: 0.8, data_multiplier: 1.5}
mobility:
  backend: sumo
  network: {grid_number: 11, grid_length_m: 200.0, lanes: 3, speed_mps: 13.0, traffic_lights: true}
  route_waypoints: 8
  count_control_after_s: 0.0
agent:
  temperature_decay: 0.985
  server_feature_order: rate_load_uplink
twin:
  trigger_offsets_s: {1: [25.5], 2: [25.5, 500.5], 4: [25.5, 250.5, 500.5, 750.5]}
  t_dt_s: 500.0
  speedup: 25.0
  temperature_decay: 0.95
  sync_carries: weights
  mirror_task_multipliers: true
  mirror_speed_factor: true
  multi_scenarios:
    - {name: perturbed_1, perturb: 0.05}
    - {name: perturbed_2, perturb: 0.05}
    - {name: baseline}
detector:   # dt-detect: relative change of a window's feature against the reference window that fires
  window_s: 50.0
  thresholds: {demand: 0.12, data: 0.2, arrival_rate: 0.12, capacity: 0.05, vehicles: 0.08, latency: 1.0}
  cooldown_s: 100.0
  min_tasks: 40
random_policy: {local_probability: 0.058823529411764705}   # 1/17: uniform over local + 16 servers
