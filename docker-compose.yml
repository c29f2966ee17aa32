# One site: the Zenoh router, one gantry's services (with the simulated greenhouse standing in for
# hardware) and the trainer. `leafgrasp up` runs the same services, commands and environment as
# local processes (tests/unit/test_compose.py keeps the two in agreement).
#
# The sim creates the gantry and gripper pseudo-terminals; sim and motion share the host's
# /dev/pts so motion opens them by the links the sim writes into the shared data volume. On real
# hardware drop the sim service and map the controllers instead (devices: /dev/ttyACM0, /dev/ttyUSB0)
# with LEAFGRASP_MOTION_GANTRY_PORT / LEAFGRASP_MOTION_GRIPPER_PORT pointing at them.
#
# Set LEAFGRASP_API_TOKEN (16+ characters) in the environment or an .env file: the services bind
# 0.0.0.0 inside the compose network and refuse to start without a token outside development.
#
# Zenoh is locked down: `provision` runs first and writes fresh per-service credentials (0600,
# one folder per user: each container mounts its own folder only), the router's config (user/
# password dictionary, deny-by-default access control derived from shared/zenoh_io/keys.py) and,
# once, the release key pair: the private key into the trainer's volume, the public key alone
# into the gantries' volume. The router's port is published on the host's loopback only; set
# LEAFGRASP_ZENOH_PUBLISH=0.0.0.0 (or one interface's address) when gantry computers connect
# from elsewhere. The router image's version is the clients' eclipse-zenoh version
# (tests/unit/test_compose.py checks it).

x-service-env: &service-env
  LEAFGRASP_GANTRY_ID: g1
  LEAFGRASP_ZENOH_CONNECT: tcp/router:7447
  LEAFGRASP_ENVIRONMENT: production
  LEAFGRASP_THREADS: "1"
  LEAFGRASP_DATA_DIR: /data/g1
  LEAFGRASP_API_TOKEN: ${LEAFGRASP_API_TOKEN:?set LEAFGRASP_API_TOKEN}

x-healthcheck: &healthcheck
  interval: 5s
  timeout: 3s
  retries: 30
  start_period: 20s

services:
  provision:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: ["leafgrasp", "provision", "--zenoh-dir", "/zenoh", "--gantries", "g1",
              "--private-key-dir", "/trainer-keys", "--public-key-dir", "/public-keys",
              "--router-listen", "tcp/0.0.0.0:7447", "--router-config", "/zenoh/router/router.json5",
              "--router-dictionary-path", "/zenoh/usrpwd.txt"]
    volumes: ["zenoh-auth:/zenoh", "trainer-keys:/trainer-keys", "public-keys:/public-keys"]
    restart: "no"

  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/zenoh/router.json5"]
    volumes:
      - {type: volume, source: zenoh-auth, target: /zenoh, read_only: true, volume: {subpath: router}}
    ports: ["${LEAFGRASP_ZENOH_PUBLISH:-127.0.0.1}:7447:7447"]
    depends_on:
      provision: {condition: service_completed_successfully}
    restart: unless-stopped

  sim:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: ["python", "-m", "services.sim"]
    environment:
      <<: *service-env
      LEAFGRASP_SIM_HTTP_HOST: 0.0.0.0
      LEAFGRASP_SIM_HTTP_ADVERTISE_URL: http://sim:8105
      LEAFGRASP_SIM_HTTP_PORT: "8105"
      LEAFGRASP_SIM_GANTRY_LINK: /data/g1/sim/gantry
      LEAFGRASP_SIM_GRIPPER_LINK: /data/g1/sim/gripper
      LEAFGRASP_SIM_BED_SEED: "1"
    volumes: ["gantry-data:/data", "/dev/pts:/dev/pts"]
    healthcheck: {<<: *healthcheck, test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8105/readyz')"]}
    ports: ["8105:8105"]
    restart: unless-stopped

  perception:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: ["python", "-m", "services.perception"]
    environment:
      <<: *service-env
      LEAFGRASP_PERCEPTION_HTTP_HOST: 0.0.0.0
      LEAFGRASP_PERCEPTION_HTTP_ADVERTISE_URL: http://perception:8101
      LEAFGRASP_PERCEPTION_HTTP_PORT: "8101"
      LEAFGRASP_PERCEPTION_CAMERA: sim
      LEAFGRASP_PERCEPTION_SIM_URL: http://sim:8105
      LEAFGRASP_ZENOH_CREDENTIALS: /run/zenoh/zenoh.json
    volumes:
      - gantry-data:/data
      - {type: volume, source: zenoh-auth, target: /run/zenoh, read_only: true, volume: {subpath: perception@g1}}
    depends_on:
      router: {condition: service_started}
      sim: {condition: service_healthy}
    healthcheck: {<<: *healthcheck, test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8101/readyz')"]}
    ports: ["8101:8101"]
    restart: unless-stopped

  grasp:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: ["python", "-m", "services.grasp"]
    environment:
      <<: *service-env
      LEAFGRASP_GRASP_HTTP_HOST: 0.0.0.0
      LEAFGRASP_GRASP_HTTP_ADVERTISE_URL: http://grasp:8102
      LEAFGRASP_GRASP_HTTP_PORT: "8102"
      LEAFGRASP_GRASP_PUBLIC_KEY: /keys/release_signing_key.pub.pem
      LEAFGRASP_ZENOH_CREDENTIALS: /run/zenoh/zenoh.json
    volumes:
      - gantry-data:/data
      - public-keys:/keys:ro
      - {type: volume, source: zenoh-auth, target: /run/zenoh, read_only: true, volume: {subpath: grasp@g1}}
    depends_on:
      router: {condition: service_started}
      perception: {condition: service_healthy}
    healthcheck: {<<: *healthcheck, test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8102/readyz')"]}
    ports: ["8102:8102"]
    restart: unless-stopped

  motion:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: ["python", "-m", "services.motion"]
    environment:
      <<: *service-env
      LEAFGRASP_MOTION_HTTP_HOST: 0.0.0.0
      LEAFGRASP_MOTION_HTTP_ADVERTISE_URL: http://motion:8103
      LEAFGRASP_MOTION_HTTP_PORT: "8103"
      LEAFGRASP_MOTION_GANTRY_PORT: /data/g1/sim/gantry
      LEAFGRASP_MOTION_GRIPPER_PORT: /data/g1/sim/gripper
      # the sim's XM430 emulator answers from a Python thread on shared cores, not in a servo's 1 ms
      LEAFGRASP_MOTION_GRIPPER_REPLY_TIMEOUT_S: "0.25"
      LEAFGRASP_MOTION_PLAN_SOURCE: zenoh
      LEAFGRASP_ZENOH_CREDENTIALS: /run/zenoh/zenoh.json
    volumes:
      - gantry-data:/data
      - /dev/pts:/dev/pts
      - {type: volume, source: zenoh-auth, target: /run/zenoh, read_only: true, volume: {subpath: motion@g1}}
    depends_on:
      router: {condition: service_started}
      sim: {condition: service_healthy}
      grasp: {condition: service_healthy}
    healthcheck: {<<: *healthcheck, test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8103/readyz')"]}
    ports: ["8103:8103"]
    restart: unless-stopped

  trainer:
    build: {context: ., dockerfile: docker/Dockerfile.trainer}
    command: ["python", "-m", "services.trainer"]
    environment: &trainer-env
      LEAFGRASP_ZENOH_CONNECT: tcp/router:7447
      LEAFGRASP_ENVIRONMENT: production
      LEAFGRASP_THREADS: "1"
      LEAFGRASP_DATA_DIR: /data/trainer
      LEAFGRASP_API_TOKEN: ${LEAFGRASP_API_TOKEN:?set LEAFGRASP_API_TOKEN}
      LEAFGRASP_TRAINER_HTTP_HOST: 0.0.0.0
      LEAFGRASP_TRAINER_HTTP_ADVERTISE_URL: http://trainer:8104
      LEAFGRASP_TRAINER_HTTP_PORT: "8104"
      LEAFGRASP_TRAINER_DATA_DIR: /data/trainer
      LEAFGRASP_TRAINER_PRIVATE_KEY_PATH: /keys/release_signing_key.pem
      # The site dataset, the model registry (versions with their ONNX bytes, aliases, champion
      # changes, gate decisions, the release sequence) and the trainers' leadership on
      # PostgreSQL: trainer-standby below, with the same URL and key, takes over within seconds.
      LEAFGRASP_TRAINER_DATABASE_URL: postgresql+psycopg://leafgrasp:${LEAFGRASP_POSTGRES_PASSWORD:?set LEAFGRASP_POSTGRES_PASSWORD}@postgres:5432/leafgrasp
      LEAFGRASP_ZENOH_CREDENTIALS: /run/zenoh/zenoh.json
    volumes:
      - trainer-data:/data
      - trainer-keys:/keys:ro
      - {type: volume, source: zenoh-auth, target: /run/zenoh, read_only: true, volume: {subpath: trainer}}
    depends_on:
      router: {condition: service_started}
      postgres: {condition: service_healthy}
    healthcheck: {<<: *healthcheck, test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8104/readyz')"]}
    ports: ["8104:8104"]
    restart: unless-stopped

  # The second trainer: stands by on the advisory lock and leads when the first one dies. It
  # shares nothing with it but the database (and the release key): its data volume is its own,
  # the registry's versions come from PostgreSQL. On another host, run this service there with
  # the URL naming this postgres.
  trainer-standby:
    build: {context: ., dockerfile: docker/Dockerfile.trainer}
    command: ["python", "-m", "services.trainer"]
    environment:
      <<: *trainer-env
      LEAFGRASP_TRAINER_HTTP_ADVERTISE_URL: http://trainer-standby:8104
    volumes:
      - trainer-standby-data:/data
      - trainer-keys:/keys:ro
      - {type: volume, source: zenoh-auth, target: /run/zenoh, read_only: true, volume: {subpath: trainer}}
    depends_on:
      router: {condition: service_started}
      postgres: {condition: service_healthy}
    healthcheck: {<<: *healthcheck, test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8104/readyz')"]}
    ports: ["8106:8104"]
    restart: unless-stopped

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: leafgrasp
      POSTGRES_DB: leafgrasp
      POSTGRES_PASSWORD: ${LEAFGRASP_POSTGRES_PASSWORD:?set LEAFGRASP_POSTGRES_PASSWORD}
    volumes: ["postgres-data:/var/lib/postgresql/data"]
    healthcheck: {<<: *healthcheck, test: ["CMD", "pg_isready", "-U", "leafgrasp", "-d", "leafgrasp"]}
    restart: unless-stopped

  # The site's API and dashboard: finds every gantry by liveliness (no list of them here) and asks
  # each service where its HTTP API is (the *_HTTP_ADVERTISE_URL above, names on this network).
  ops:
    build: {context: ., dockerfile: docker/Dockerfile}
    command: ["python", "-m", "services.ops"]
    environment:
      LEAFGRASP_ZENOH_CONNECT: tcp/router:7447
      LEAFGRASP_ENVIRONMENT: production
      LEAFGRASP_THREADS: "1"
      LEAFGRASP_DATA_DIR: /data/ops
      LEAFGRASP_API_TOKEN: ${LEAFGRASP_API_TOKEN:?set LEAFGRASP_API_TOKEN}
      LEAFGRASP_OPS_HTTP_HOST: 0.0.0.0
      LEAFGRASP_OPS_HTTP_ADVERTISE_URL: http://ops:8100
      LEAFGRASP_OPS_HTTP_PORT: "8100"
      LEAFGRASP_ZENOH_CREDENTIALS: /run/zenoh/zenoh.json
    volumes:
      - {type: volume, source: zenoh-auth, target: /run/zenoh, read_only: true, volume: {subpath: ops}}
    depends_on:
      router: {condition: service_started}
    healthcheck: {<<: *healthcheck, test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8100/readyz')"]}
    ports: ["8100:8100"]
    restart: unless-stopped

volumes:
  gantry-data: {}
  trainer-data: {}
  trainer-standby-data: {}
  postgres-data: {}
  zenoh-auth: {}      # written by provision: one folder per Zenoh user, the router's own
  trainer-keys: {}    # the release signing key pair: mounted by the trainer only
  public-keys: {}     # the release public key alone: mounted by the gantries
