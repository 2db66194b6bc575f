# The robot stack. One image for every service (deploy/Dockerfile); the graph is read by
# `cabbage up` too, so each service's command is a plain list and its settings are CABBAGE_*
# variables (deploy/env/*.env, then `environment:`).
#
#   deploy/make-certs.sh deploy/certs robot1.local       # once: CA, router and farm certificates
#   docker compose --profile robot up -d                  # real camera + Livox Mid-40
#   docker compose --profile sim up -d                    # simulated field: camera + virtual Mid-40
#   docker compose --profile sim --profile gpu up -d --scale detector=0   # detector on the GPU
#   docker compose --profile sim up -d --scale detector=2  # two CPU detectors share the frames
#
# Network: the services talk to the router over plain TCP on the compose network. lidar runs on
# the host network (the Livox sensor broadcasts on UDP and is answered from the host's address)
# and reaches the router through 127.0.0.1:7447, which is published on the loopback only. The farm
# reaches the router on 7448, TLS with mutual authentication (deploy/zenoh/router.json5).
# Shared memory: every container shares the router's IPC namespace and may lock memory (IPC_LOCK),
# so Zenoh's shared-memory transport works between them (payloads of >= 3 KB: images, clouds,
# frames). Zenoh locks its segments in RAM: without the capability a container may lock 8 MiB, its
# segments fail with ENOMEM and, where its neighbours can lock theirs, it cannot map them either and
# loses every message in them (1 of 30 images). So a process that cannot lock (a container without
# the capability, a tool an ordinary user runs on the host) turns shared memory off for itself and is
# sent copies (shared/shm.py). Measured in deploy/README.md ("Shared memory").
# Compose v2 (`docker compose`) and v1.29 (`docker-compose`, the package of Debian 12 and Ubuntu
# 22.04) both run this file: no top-level `name:`, which v1 refuses; the project name, cabbage,
# comes from .env beside this file, which both read (and `cabbage up` too, for ${...} defaults).

x-service: &service
  image: ${CABBAGE_IMAGE:-cabbage-perception:latest}
  build:
    context: .
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  init: true
  # Root in the container without any of the fourteen capabilities Docker grants by default (no
  # setuid, no raw sockets, no chown, no bypassing file permissions: the router alone keeps that,
  # below), with IPC_LOCK for Zenoh's shared memory (above), and no-new-privileges, so nothing the
  # process runs may gain any.
  cap_drop: [ALL]
  cap_add: [IPC_LOCK]
  security_opt: ["no-new-privileges:true"]
  stop_signal: SIGTERM
  stop_grace_period: 5s
  ipc: "service:router"
  env_file: [deploy/env/robot.env]
  depends_on:
    router:
      condition: service_healthy
  logging:
    driver: json-file
    options: { max-size: "10m", max-file: "3" }

# A check is a Python process with one Zenoh session, 0.05 s of CPU (shared/healthcheck.py imports
# Zenoh and msgpack only; with the bus's imports it was 0.4 s), started by the engine's exec: 0.18 s
# of CPU in all on the 2-core dev machine (20 `docker exec ... shared.healthcheck` in a row, Docker
# 20.10). The first check runs one interval after the start (no start_interval: Compose refuses it
# on engines older than Docker 25, API 1.44, and a robot's may well be older), and every service
# waits for the router's: the router is checked every 10 s, the others, which nothing waits for,
# every 30 s. Seven checks every 10 s took 9-12 % of a core there (the sim profile in containers:
# 519-583 Objects messages a minute against 572-577 with no checks, 3 alternating pairs); this way
# the engine's shims, whose children the checks are, take 3.9-5.0 % against 9.8-10.9 (3 alternating
# pairs, 2026-12-24), and all seven are healthy 31 s after `up -d` instead of 11-12 s (each service
# starts as soon as the router is healthy, as before).
x-health: &health
  interval: 30s
  timeout: 5s
  retries: 3
  start_period: 30s

services:
  router:
    <<: *service
    command: ["python", "-m", "services.router", "--config", "deploy/zenoh/router.json5"]
    ipc: shareable
    shm_size: "512m"
    # DAC_OVERRIDE reads deploy/certs/router.key, which make-certs.sh leaves readable by the user who
    # ran it alone (mode 600): root without it is refused another user's file. Not DAC_READ_SEARCH,
    # which would also open Docker's seccomp profile to open_by_handle_at (a way out to the host's
    # files through the bind mount).
    cap_add: [IPC_LOCK, DAC_OVERRIDE]
    depends_on: []
    environment:
      CABBAGE_ZENOH_LISTEN: ${CABBAGE_ROUTER_LISTEN:-tcp/0.0.0.0:7447,tls/0.0.0.0:7448}
    ports:
      - "127.0.0.1:7447:7447"   # robot services on the host network (lidar); never off the robot
      - "7448:7448"             # the farm: mTLS, access control by certificate common name
    # The router's three files, not the folder: make-certs.sh leaves the CA's key and the farm's
    # there too, and with them a router could sign a farm certificate for every robot.
    volumes:
      - ./deploy/certs/ca.pem:/app/deploy/certs/ca.pem:ro
      - ./deploy/certs/router.pem:/app/deploy/certs/router.pem:ro
      - ./deploy/certs/router.key:/app/deploy/certs/router.key:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "router", "--connect", "tcp/127.0.0.1:7447"]
      interval: 10s               # what every other service waits for at the start
      start_period: 10s

  lidar:
    <<: *service
    profiles: [robot]
    command: ["python", "-m", "services.lidar"]
    network_mode: host
    env_file: [deploy/env/robot.env, deploy/env/lidar.env]
    environment:
      CABBAGE_ZENOH_CONNECT: tcp/127.0.0.1:7447   # the router's published port, seen from the host
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "lidar"]

  camera:
    <<: *service
    profiles: [robot]
    command: ["python", "-m", "services.camera"]
    env_file: [deploy/env/robot.env, deploy/env/camera.env]
    devices:
      - "${CABBAGE_CAMERA_DEVICE:-/dev/video0}:/dev/video0"
    group_add: [video]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "camera"]

  # The simulated field: one scene URL for the camera, the virtual Mid-40 and the truth publisher,
  # which build the same scene on the same host-time base and so agree without talking. The camera
  # draws at a quarter of the rig's 1624 x 1240 (406 x 310): the size the shipped detector was trained
  # at (it sees 320 px either way), for a third less of the camera's CPU than at half size with the
  # same positions (`cabbage demo --duration 60`, 2 alternating pairs: camera 37-41 -> 23-27 % of a
  # core; |err| p50 7.2 -> 6.9-7.1 mm, p95 30.6 -> 30.8-32.4 mm, 64-66 % within 10 mm at both).
  # mid40-sim is the sensor, not a bus service: a virtual Livox Mid-40 speaking the SDK 1 protocol
  # over real UDP on the host's loopback, its rays cast into the scene. lidar-sim is the real lidar
  # service connected to it (sensor address given, so no discovery broadcast is needed). The one fixed
  # port is the sensor's UDP command port, CABBAGE_MID40_PORT (default 65000, the Mid-40's own).
  mid40-sim:
    <<: *service
    profiles: [sim]
    command: ["python", "-m", "shared.cli", "lidar", "virtual", "--scene", "${CABBAGE_SIM_SCENE:-sim://field?fps=10&scale=0.25}",
              "--ip", "127.0.0.1", "--cmd-port", "${CABBAGE_MID40_PORT:-65000}", "--discovery", "127.0.0.1:55000"]
    network_mode: host
    env_file: [deploy/env/robot.env, deploy/env/sim.env]
    depends_on: []

  lidar-sim:
    <<: *service
    profiles: [sim]
    command: ["python", "-m", "services.lidar"]
    network_mode: host
    env_file: [deploy/env/robot.env, deploy/env/lidar.env, deploy/env/sim.env]
    environment:
      CABBAGE_ZENOH_CONNECT: tcp/127.0.0.1:7447
      CABBAGE_DEVICE_IP: 127.0.0.1
      CABBAGE_DEVICE_CMD_PORT: "${CABBAGE_MID40_PORT:-65000}"   # the sensor's port, as mid40-sim's --cmd-port
    depends_on:
      router:
        condition: service_healthy
      mid40-sim:
        condition: service_started
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "lidar"]

  camera-sim:
    <<: *service
    profiles: [sim]
    command: ["python", "-m", "services.camera"]
    env_file: [deploy/env/robot.env, deploy/env/camera.env, deploy/env/sim.env]
    environment:
      CABBAGE_SOURCE: "${CABBAGE_SIM_SCENE:-sim://field?fps=10&scale=0.25}"
      # Raw frames through Zenoh's shared memory (0.4 MB at quarter scale): no JPEG encode here and
      # no decode in the detector, about 9 % of a core on this machine (camera 41 -> 36 %,
      # detector 43 -> 39 % in `cabbage demo`, at half scale); the robot's camera.env keeps JPEG.
      CABBAGE_ENCODING: bgr8
      CABBAGE_MAX_FPS: "0"   # the scene's fps paces the simulated camera (camera.env's 10 is for a device)
      CABBAGE_STAMP_OFFSET_MS: "0"   # its frames are stamped at mid-exposure already (camera.env's is for a device)
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "camera"]

  sim:
    <<: *service
    profiles: [sim]
    # Ground truth for scoring: it yields the CPU to the services it scores (its messages carry
    # their instant's stamp, so a late one is still right), and makes it only while something
    # subscribes (cabbage demo's observer, the e2e tests): 3-4 % of a core with no subscriber
    # against 23-29 % with one (3 alternating pairs, 15 s each, 2026-12-24). It also plays the odometry fusion-sim
    # deskews by, which is pipeline: fusion extrapolates 60 ms past the newest pose, a frame later
    # than that is fused alone (fusion's `odometry.missing` counter shows whether nice 10 costs it).
    command: ["nice", "-n", "10", "python", "-m", "services.sim"]
    # nice ranks threads within a container only; between containers the engine shares the CPU by
    # cgroup weight, so the same yield takes nice 10's weight for the container (110 of 1024). The
    # sim profile in containers, 3 alternating pairs without -> with (2026-12-24, observer on the
    # host, 60 s each): Objects a minute 572 / 537 / 525 -> 589 / 583 / 570, latency p50 87 / 123 /
    # 156 -> 102 / 92 / 106 ms, p99 350 / 490 / 395 -> 288 / 312 / 400 ms, max 621-1092 -> 354-635 ms.
    cpu_shares: 110
    env_file: [deploy/env/robot.env, deploy/env/sim.env]
    environment:
      CABBAGE_SIM_URL: "${CABBAGE_SIM_SCENE:-sim://field?fps=10&scale=0.25}"   # truth at the scene's fps
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "sim"]

  sync: &sync
    <<: *service
    profiles: [robot]
    command: ["python", "-m", "services.sync"]
    env_file: [deploy/env/robot.env, deploy/env/sync.env]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "sync"]

  # The same sync for the simulated field, whose fusion deskews every point by odometry: there each
  # image takes the points from 75 ms before it to 25 ms after, the whole stream at 10 Hz for the
  # wait of +-25 ms (which keeps a moving robot's frame sharp without odometry, and drops half the
  # points). `cabbage bench fusion --field`, with fusion-sim's 0.4 deg window: |err| p50 5.1 -> 4.3 mm,
  # p95 33.7 -> 29.3 mm against +-25 ms at 0.6 deg. The two add up to the period of the scene's
  # fps=10: at another CABBAGE_SIM_SCENE fps, make them add up to 1000 / fps ms.
  sync-sim:
    <<: *sync
    profiles: [sim]
    environment:
      CABBAGE_WINDOW_MS: "75"
      CABBAGE_WINDOW_AHEAD_MS: "25"

  detector:
    <<: *service
    command: ["python", "-m", "services.detector"]
    env_file: [deploy/env/robot.env, deploy/env/detector.env]
    volumes:
      - ./runs:/app/runs:ro      # trained weights / exported models
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "detector"]
      start_period: 60s           # model load

  # Its own image: the one of every other service holds a CPU-only torch, which the detector
  # refuses to start on cuda:0. Built from the same Dockerfile with a CUDA torch (PyPI's own build
  # by default, several GB; a site's mirror or PyTorch's cuXXX index through CABBAGE_GPU_TORCH_INDEX).
  detector-gpu:
    <<: *service
    image: ${CABBAGE_GPU_IMAGE:-cabbage-perception:gpu}
    build:
      context: .
      dockerfile: deploy/Dockerfile
      args:
        TORCH_VARIANT: cuda
        TORCH_INDEX: ${CABBAGE_GPU_TORCH_INDEX:-https://pypi.org/simple}
    profiles: [gpu]
    command: ["python", "-m", "services.detector"]
    env_file: [deploy/env/robot.env, deploy/env/detector.env]
    environment:
      CABBAGE_INSTANCE: gpu
      CABBAGE_BACKEND: torch
      CABBAGE_DEVICE: "cuda:0"
    volumes:
      - ./runs:/app/runs:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "detector"]
      start_period: 60s

  fusion:
    <<: *service
    profiles: [robot]
    command: ["python", "-m", "services.fusion"]
    env_file: [deploy/env/robot.env, deploy/env/fusion.env]
    environment:
      CABBAGE_CAMERA_INFO: ${CABBAGE_CALIB:-deploy/calib}/camera_info.yaml
      CABBAGE_EXTRINSIC: ${CABBAGE_CALIB:-deploy/calib}/extrinsic.yaml
    # CABBAGE_CALIB: this robot's calibration folder as an absolute path (unset: deploy/calib). It is
    # mounted at the same path in the container, so the two file paths above hold there and for
    # `cabbage up` alike.
    volumes:
      - ${CABBAGE_CALIB:-./deploy/calib}:${CABBAGE_CALIB:-/app/deploy/calib}:ro
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "fusion"]

  # The same fusion with the simulator's rig (deploy/calib/sim: `cabbage fusion sim-calib`, in the image).
  fusion-sim:
    <<: *service
    profiles: [sim]
    command: ["python", "-m", "services.fusion"]
    env_file: [deploy/env/robot.env, deploy/env/fusion.env, deploy/env/sim.env]
    environment:
      CABBAGE_CAMERA_INFO: deploy/calib/sim/camera_info.yaml
      CABBAGE_EXTRINSIC: deploy/calib/sim/extrinsic.yaml
      # The simulator plays the robot's odometry: each cloud is deskewed to its image's instant
      # and the last 10 frames (1 s, every point of it with sync-sim's -75/+25 ms) are merged while
      # driving, which allows a tight 0.4 deg window around each box's ray, where a median follows
      # the leaves better than a quadric (`cabbage bench fusion --field`, 5 seeds: |err| p50
      # 15.0 -> 4.3 mm, p95 103 -> 29 mm against one frame at 3 deg).
      CABBAGE_ODOMETRY: "true"
      CABBAGE_ACCUMULATE_FRAMES: "10"
      CABBAGE_RAY_RADIUS_DEG: "0.4"
      CABBAGE_ESTIMATOR: median
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "shared.healthcheck", "fusion"]
