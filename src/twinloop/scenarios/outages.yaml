# A world that no trigger schedule can know: the reference's settings, its warm-up, then one long phase with
# phase 1's load, during which single RSUs fail at random times (drawn per seed). Not in the paper: it is where
# the orchestrator's change detector (`dt-detect`) is compared with fixed schedules (issue 11).
name: outages
description: >-
  The reference scenario's servers, channel, agent and twin; warm-up as in the reference, then 3000 s of phase
  1's load (65 vehicles, a task every 8 s, speed factor 0.7) with four unannounced outages of one RSU each
  (300 s at 5 % of its rate, each RSU and start drawn per seed in 600-3400 s). One RSU of 2-3.5 GHz is 4-8 % of
  the 46 GHz in all, so the detector's capacity threshold is 3 % here (5 % in the reference).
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
  first_task_mean_s: 8.0
  arrival_clock: step
phases:
  - {name: warmup, start_s: 0, end_s: 500, vehicles: 45, arrival_mean_s: 10.0, weights: [2, 2, 2, 2, 7, 8],
     twin_triggers: false}
  - {name: steady, start_s: 500, end_s: 3500, vehicles: 65, arrival_mean_s: 8.0, weights: [1, 1, 2, 3, 3, 10],
     speed_factor: 0.7}
outages: {count: 4, duration_s: 300.0, rate_factor: 0.05, earliest_s: 600.0, latest_s: 3400.0}
mobility:
  backend: sumo
  network: {grid_number: 11, grid_length_m: 200.0, lanes: 3, speed_mps: 13.0, traffic_lights: true}
  route_waypoints: 8
  count_control_after_s: 5.0
agent:
  temperature_decay: 0.985
  server_feature_order: load_rate_uplink
twin:
  trigger_offsets_s: {1: [25.5], 2: [25.5, 500.5], 4: [25.5, 250.5, 500.5, 750.5]}
  t_dt_s: 500.0
  speedup: 25.0
  temperature_decay: 0.95
  sync_carries: full
  mirror_task_multipliers: false
  mirror_speed_factor: false
  multi_scenarios:
    - {name: slight_traffic, speed: 0.95, demand: 1.05}
    - {name: compute_surge, data: 1.05}
    - {name: baseline}
detector:   # dt-detect: relative change of a window's feature against the reference window that fires
  window_s: 50.0
  thresholds: {demand: 0.12, data: 0.2, arrival_rate: 0.12, capacity: 0.03, vehicles: 0.08, latency: 1.0}
  cooldown_s: 100.0
  min_tasks: 40
random_policy: {local_probability: 0.047619047619047616}   # 1/21
