# The reference scenario (servers' rates, tasks, phases, agent, twin: exactly) on a netgenerate spider network
# instead of the grid (docs/model.md, "Road networks").
name: spider
description: >-
  The reference scenario's load and phases on a spider road network (8 arms, 5 rings 200 m apart, no centre
  junction) instead of the grid; the 16 RSUs placed by the lattice rule, 4 x 4 over the network's 2 km box.
step_s: 0.5
channel: {tx_power_dbm: 30.0, noise_power_w: 1.0e-13, path_loss_exponent: 4.0, bandwidth_hz: 1.0e6, reference_distance_m: 1.0}
servers:   # placed by mobility.network.rsu_placement: where the reference has them (the same 2 km box)
  - {rate_hz: 2.0e+09}   # server0
  - {rate_hz: 2.0e+09}   # server1
  - {rate_hz: 2.0e+09}   # server2
  - {rate_hz: 2.0e+09}   # server3
  - {rate_hz: 3.5e+09}   # server4
  - {rate_hz: 3.5e+09}   # server5
  - {rate_hz: 3.5e+09}   # server6
  - {rate_hz: 3.5e+09}   # server7
  - {rate_hz: 3.5e+09}   # server8
  - {rate_hz: 3.5e+09}   # server9
  - {rate_hz: 3.5e+09}   # server10
  - {rate_hz: 3.5e+09}   # server11
  - {rate_hz: 2.5e+09}   # server12
  - {rate_hz: 2.5e+09}   # server13
  - {rate_hz: 2.5e+09}   # server14
  - {rate_hz: 2.5e+09}   # server15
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
  - {name: phase1, start_s: 500, end_s: 1500, vehicles: 65, arrival_mean_s: 8.0, weights: [1, 1, 2, 3, 3, 10],
     speed_factor: 0.7}
  - name: phase2
    start_s: 1500
    end_s: 2500
    vehicles: 60
    arrival_mean_s: 6.666666666666667
    weights: [2, 3, 3, 3, 4, 6]
    speed_factor: 0.85
    server_rates_hz: {0: 1.2e9, 1: 0.9e9, 2: 0.8e9, 3: 0.7e9, 12: 0.7e9, 13: 0.8e9, 14: 0.9e9, 15: 1.2e9}
  - {name: phase3, start_s: 2500, end_s: 3500, vehicles: 55, arrival_mean_s: 8.0, weights: [1, 2, 2, 3, 10, 3],
     speed_factor: 0.85, demand_multiplier: 0.8, data_multiplier: 1.5}
mobility:
  backend: sumo
  network:
    type: spider
    spider: {arms: 8, circles: 5, space_m: 200.0, omit_center: true}
    lanes: 3
    speed_mps: 13.0
    traffic_lights: true
    rsu_placement: {rule: lattice, rows: 4, cols: 4}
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
  thresholds: {demand: 0.12, data: 0.2, arrival_rate: 0.12, capacity: 0.05, vehicles: 0.08, latency: 1.0}
  cooldown_s: 100.0
  min_tasks: 40
random_policy: {local_probability: 0.047619047619047616}   # 1/21
