# TwinLoop on Docker Compose: the same system as `twinloop up`, one container per service.
#
#   make images                                   # build (online, or offline where nothing can be pulled);
#                                                 # also writes secrets/: the REST token (mutating REST calls need
#                                                 # it) and every service's Zenoh credentials (the router lets in
#                                                 # only them, each with its own access rules, proto/acl.py)
#   docker compose up -d --scale vehicle_agent=3  # run; dashboard on http://127.0.0.1:8080/, API docs at /docs
#   docker compose up -d --scale vehicle_agent=5  # rescale mid-run: vehicles move with their agent state
#   docker compose down                           # stop; the results volume stays (down -v removes it too)
#
# Every setting is an environment variable (shell or .env): see "Docker Compose" in README.md.
name: ${TWINLOOP_PROJECT:-twinloop}

x-hardened: &hardened         # every container: no capabilities, no privilege gain, a read-only root
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  read_only: true
  tmpfs: [/tmp]               # readiness files, Python's and matplotlib's scratch
  pids_limit: 2048            # processes and threads (17 RSU processes with Zenoh's and torch's threads fit)
  logging:                    # rotated: a week-long run cannot fill the disk
    driver: json-file
    options: {max-size: "20m", max-file: "5"}

x-core: &core
  <<: *hardened
  image: twinloop/core:${TWINLOOP_VERSION:-0.1.0}
  pull_policy: never          # built by `make images` (or by the pt_simulator service's build below)
  init: true                  # reaps the twin's worker processes; forwards SIGTERM
  restart: on-failure
  mem_limit: ${TWINLOOP_CORE_MEMORY:-3g}
  environment: &env
    TWINLOOP_ZENOH: tls/router:7447   # explicit endpoint (multicast scouting does not cross Docker networks), TLS:
    TWINLOOP_ZENOH_CA_FILE: /run/secrets/zenoh_ca   # the router's certificate must come from this authority
    TWINLOOP_ZENOH_KEY_FILE: /run/secrets/zenoh_key   # mutual TLS: the service's own certificate (common name:
    TWINLOOP_ZENOH_CERT_FILE: /run/secrets/zenoh_cert  # its role), from the same authority
    TWINLOOP_DEPLOYMENT: ${TWINLOOP_DEPLOYMENT:-default}
    TWINLOOP_LOG: ${TWINLOOP_LOG:-INFO}
    # one JSON object a log line (time, level, service, run id, vehicle/host/RSU/job ids); readable with
    # `docker compose logs --no-log-prefix | jq -rR '. as $l | try (fromjson | "\(.time) \(.service)
    # \(.level) \(.message)") catch $l'` (Zenoh's own lines stay plain text)
    TWINLOOP_LOG_FORMAT: ${TWINLOOP_LOG_FORMAT:-json}
    # a service whose worker (or the PT's tick loop) has made no progress this long exits: restart: on-failure
    # brings it back (services.common.Service.ready)
    TWINLOOP_STALL_EXIT_S: ${TWINLOOP_STALL_EXIT_S:-300}
    MPLCONFIGDIR: /tmp/matplotlib   # the root filesystem is read-only: scratch goes to the /tmp tmpfs,
    TWINLOOP_CACHE: /tmp/twinloop   # the generated SUMO network (twinloop.mobility's cache) too
  healthcheck: &ready         # live: the ready file was refreshed within 30 s (services/healthcheck.py)
    test: ["CMD", "python", "-m", "services.healthcheck"]
    interval: 2s
    timeout: 5s
    retries: 15
    start_period: 300s
  depends_on:
    router:
      condition: service_started   # clients retry until the router answers (TWINLOOP_ROUTER__CONNECT_S)

x-agent: &agent
  <<: *core
  image: twinloop/agent:${TWINLOOP_VERSION:-0.1.0}
  mem_limit: ${TWINLOOP_AGENT_MEMORY:-8g}   # a host of 250 agents holds ~1.7 GB; the twin of 1000 ~5 GB

services:
  router:
    <<: *hardened
    image: twinloop/router:${TWINLOOP_VERSION:-0.1.0}
    build: {context: ., dockerfile: docker/router.Dockerfile}   # eclipse/zenoh; offline: the Python router
    init: true
    restart: on-failure
    mem_limit: ${TWINLOOP_ROUTER_MEMORY:-2g}
    # the whole configuration from `make secrets`: listen, authentication, the access rules (default deny)
    command: ["-c", "/run/secrets/zenoh_router.json5", "--rest-http-port", "none"]
    secrets:                  # zenohd takes a configuration file by its extension
      - {source: zenoh_router, target: zenoh_router.json5}
      - zenoh_users
      - zenoh_router_key
      - zenoh_router_cert
      - zenoh_ca              # mutual TLS: every client's certificate must come from this authority
    ports:
      - "${TWINLOOP_ZENOH_BIND:-127.0.0.1}:${TWINLOOP_ZENOH_PORT:-7447}:7447"   # for tools on the host

  rsu_server:                 # one container, one process per RSU of the scenario
    <<: *core
    command: ["services.rsu_server", "--all"]
    environment: {<<: *env, TWINLOOP_ZENOH_USER: rsu, TWINLOOP_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_rsu,
                  TWINLOOP_ZENOH_RSU_PASSWORDS_FILE: /run/secrets/zenoh_rsu_passwords}   # each RSU its own identity
    secrets: [zenoh_rsu, zenoh_rsu_passwords, zenoh_ca, {source: zenoh_rsu_key, target: zenoh_key},
              {source: zenoh_rsu_cert, target: zenoh_cert}]

  pt_simulator:
    <<: *core
    build: {context: ., dockerfile: docker/Dockerfile, target: core}
    pull_policy: missing
    command:
      - services.pt_simulator
      - --scenario=${TWINLOOP_SCENARIO:-paper}
      - --time-scale=${TWINLOOP_TIME_SCALE:-1.0}
      - --seed=${TWINLOOP_SEED:-1}
      - --clock=${TWINLOOP_CLOCK:-realtime}
      - --speed=${TWINLOOP_SPEED:-1.0}
      - --min-hosts=${TWINLOOP_MIN_HOSTS:-1}
      - --backup-every-s=${TWINLOOP_BACKUP_EVERY_S:-30}
      # a PT that dies is restarted (restart: on-failure) and resumes its run from this checkpoint
      - --checkpoint-dir=/var/lib/twinloop/pt
      - --checkpoint-every-s=${TWINLOOP_CHECKPOINT_EVERY_S:-60}
      - --start-held
      - --linger
    volumes:
      - ${TWINLOOP_SCENARIO_DIR:-./scenarios}:/scenarios:ro   # TWINLOOP_SCENARIO=/scenarios/<file>.yaml
      - pt-checkpoint:/var/lib/twinloop/pt
    environment: {<<: *env, TWINLOOP_ZENOH_USER: pt, TWINLOOP_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_pt}
    secrets: [zenoh_pt, zenoh_ca, {source: zenoh_pt_key, target: zenoh_key}, {source: zenoh_pt_cert, target: zenoh_cert}]

  vehicle_agent:              # scalable: docker compose up --scale vehicle_agent=N
    <<: *agent
    command: ["services.vehicle_agent"]
    environment:
      <<: *env
      TWINLOOP_CAPACITY: ${TWINLOOP_HOST_CAPACITY:-0}   # vehicles per container (0: no limit)
      TWINLOOP_ZENOH_USER: host
      TWINLOOP_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_host
    secrets: [zenoh_host, zenoh_ca, {source: zenoh_host_key, target: zenoh_key}, {source: zenoh_host_cert, target: zenoh_cert}]
    stop_grace_period: 30s    # SIGTERM: hand every vehicle back with its agent state first
    deploy:
      replicas: ${TWINLOOP_VEHICLE_AGENTS:-2}

  digital_twin:
    <<: *agent
    build: {context: ., dockerfile: docker/Dockerfile, target: agent}
    pull_policy: missing
    # each twin job's training curves as TensorBoard files next to the run's outputs (the physical side's beside them)
    command: ["services.digital_twin", "--curves-dir=/results/tensorboard/${TWINLOOP_METHOD:-dt-k1}-seed${TWINLOOP_SEED:-1}"]
    volumes:
      - results:/results
    environment: {<<: *env, TWINLOOP_ZENOH_USER: twin, TWINLOOP_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_twin}
    secrets: [zenoh_twin, zenoh_ca, {source: zenoh_twin_key, target: zenoh_key}, {source: zenoh_twin_cert, target: zenoh_cert}]

  orchestrator:
    <<: *core
    command:
      - services.orchestrator
      - --host=0.0.0.0
      - --port=8080
      - --method=${TWINLOOP_METHOD:-dt-k1}
      - --out=/results
    environment:
      <<: *env
      TWINLOOP_REST_TOKEN_FILE: /run/secrets/rest_token   # it binds beyond loopback: the token is required
      TWINLOOP_ALLOWED_HOSTS: ${TWINLOOP_ALLOWED_HOSTS:-}   # Host names to answer besides loopback's
      TWINLOOP_ZENOH_USER: orchestrator
      TWINLOOP_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_orchestrator
    secrets: [rest_token, zenoh_orchestrator, zenoh_ca, {source: zenoh_orchestrator_key, target: zenoh_key}, {source: zenoh_orchestrator_cert, target: zenoh_cert}]
    ports:
      - "${TWINLOOP_HTTP_BIND:-127.0.0.1}:${TWINLOOP_PORT:-8080}:8080"
    volumes:
      - results:/results
    healthcheck:
      <<: *ready
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=2)"]
    depends_on:
      pt_simulator: {condition: service_healthy}
      rsu_server: {condition: service_healthy}
      digital_twin: {condition: service_healthy}

secrets:
  rest_token:                 # `make secrets` (and `make images`) writes one; send it as Authorization: Bearer
    file: ${TWINLOOP_SECRETS_DIR:-./secrets}/rest_token
  # Zenoh: the router's configuration, users and TLS certificate, one password and one client certificate per role,
  # the certificate authority (`make secrets`: services.router.credentials)
  zenoh_router: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/router.json5"}
  zenoh_users: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/users.txt"}
  zenoh_ca: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/ca.pem"}            # the local authority (make secrets)
  zenoh_router_key: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/router.key"}
  zenoh_router_cert: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/router.pem"}
  zenoh_pt: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/pt"}
  zenoh_rsu: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/rsu"}
  zenoh_rsu_passwords: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/rsu-passwords"}
  zenoh_host: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/host"}
  zenoh_twin: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/twin"}
  zenoh_orchestrator: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/orchestrator"}
  zenoh_pt_key: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/pt.key"}
  zenoh_pt_cert: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/pt.pem"}
  zenoh_rsu_key: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/rsu.key"}
  zenoh_rsu_cert: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/rsu.pem"}
  zenoh_host_key: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/host.key"}
  zenoh_host_cert: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/host.pem"}
  zenoh_twin_key: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/twin.key"}
  zenoh_twin_cert: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/twin.pem"}
  zenoh_orchestrator_key: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/orchestrator.key"}
  zenoh_orchestrator_cert: {file: "${TWINLOOP_SECRETS_DIR:-./secrets}/zenoh/orchestrator.pem"}

volumes:
  results:                    # tasks.csv, table.md, plots, run.json of the run
  pt-checkpoint:              # the PT's last checkpoint while its run is under way (removed at the run's end)
