# A virtual valve bench: `docker compose up`, then open the address the viewer prints,
# http://localhost:9090/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9876%2Fproxy (Rerun's web viewer on the live bench).
# Every service connects to the Zenoh router by its service name; nothing assumes one host.

x-service: &service
  build: .
  image: valvebench:latest
  init: true                      # SIGTERM reaches Python, so recordings and reports are finished
  restart: unless-stopped
  depends_on: [router]
  environment: &env
    VALVEBENCH_BENCH_ID: bench
    VALVEBENCH_MODE: realtime
    VALVEBENCH_ZENOH_MODE: client
    VALVEBENCH_CONNECT: tcp/router:7447
    VALVEBENCH_SCENARIO: paper-steps-1200

# what the three control services add for realtime (each warns and runs normally without it);
# to place them as `valvebench up` does, all on one core the viewer does not use, add e.g.
# `cpuset: "1"` to plant, cpu2 and cpu1
x-realtime: &realtime
  cap_add: [SYS_NICE]                # SCHED_FIFO (CPU1 > CPU2 > plant)
  devices: ["/dev/cpu_dma_latency"]  # PM QoS: idle cores poll instead of halting
x-realtime-env: &realtime_env
  <<: *env
  VALVEBENCH_CPU_LATENCY_US: "0"

services:
  router:
    build: .
    image: valvebench:latest
    init: true
    restart: unless-stopped
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

  plant:
    <<: [*service, *realtime]
    entrypoint: ["python", "-m", "services.plant_bench"]
    command: []
    environment:
      <<: *realtime_env
      VALVEBENCH_RT_PRIORITY: "10"

  cpu2:
    <<: [*service, *realtime]
    entrypoint: ["python", "-m", "services.cpu2_fast"]
    command: []
    environment:
      <<: *realtime_env
      VALVEBENCH_RT_PRIORITY: "20"

  cpu1:
    <<: [*service, *realtime]
    entrypoint: ["python", "-m", "services.cpu1_event"]
    command: []
    environment:
      <<: *realtime_env
      VALVEBENCH_RT_PRIORITY: "30"

  # the Rerun web viewer; its servers listen on every interface of the container (outside one they keep to
  # loopback) so that the published ports reach them; ports 1:1, as the printed address names them on localhost
  viewer:
    <<: *service
    entrypoint: ["python", "-m", "valvebench.viewer"]
    command: ["--serve-web", "--bind", "0.0.0.0", "--web-port", "9090", "--grpc-port", "9876",
              "--rrd", "/data/bench.rrd"]
    ports: ["9090:9090", "9876:9876"]
    volumes: ["./runs:/data"]

  # operator CLI, run once: `docker compose run --rm cli status` or `cli inject oil-temp 90 --ramp 30s`
  cli:
    <<: *service
    restart: "no"
    profiles: [cli]
    command: ["status", "--connect", "tcp/router:7447"]
