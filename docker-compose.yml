# flexhil in containers: one container per service, all from one image (flexhil:latest, built
# offline by deploy/build-image.sh), a Zenoh router, the mission driver, and one compose profile
# per configuration (common/data/profiles/*.yaml).
#
#   deploy/build-image.sh                                   # once, and after changing the code
#   docker compose up                                       # the sim mission (.env: sim)
#   FLEXHIL_PROFILE=hil docker compose --profile hil up     # any other configuration
#   docker compose up --exit-code-from mission              # exit status = the mission's
#
# (Debian's docker-compose 1.29 reads this file alike: `docker-compose up`.)  Use the same name
# for FLEXHIL_PROFILE (the flexhil profile every container loads) and the compose profile (which
# containers start); .env sets both to sim.  The `mission` container waits for every service's
# liveliness token, takes off, explores, lands, writes ./runs/<stamp>-<profile>/ on the host
# (the files of `flexhil demo`) and exits with the mission's outcome (0: complete); every other
# container follows its liveliness token (FLEXHIL_EXIT_WITH=supervisor) and stops with it, so
# `docker compose up` returns when the mission is over.
#
# Settings (shell environment or .env): FLEXHIL_PROFILE; FLEXHIL_SPEED (sim: world speed-up,
# default 2, as flexhil demo); FLEXHIL_RUNS_DIR (host directory for runs, default ./runs);
# FLEXHIL_PROFILE_DIR (host directory of profile YAMLs, default the checkout's); FLEXHIL_UID and
# FLEXHIL_GID (the mission's user, default 1000, who must be able to write the runs directory).
#
# Networking: the router publishes 7447 on the host so an onboard computer on the lab network
# reaches it (flexhil deploy onboard --ground-router tcp/<this host>:7447). Containers that speak
# UDP to lab hardware use the host network: mocap (NatNet multicast from Motive), labsim (its
# NatNet and MAVLink stand-ins), world (the simulated autopilot's MAVLink endpoint) and onboard
# (MAVLink to the autopilot); they reach the router through the published port, so every service
# connects to tcp/zenoh-router:7447 alike.
#
# Health: every container's healthcheck asks the router for its liveliness token
# (python -m common.health, the check of `flexhil status`); a service starts once the router is
# healthy, the mission once the services all profiles share are. Restarts: on-failure, without
# limit and with a growing delay, as `flexhil up` restarts a service that dies; a service that
# stops cleanly (exit 0, the mission is over) stays stopped, and the mission is never restarted.

x-flexhil: &flexhil
  image: flexhil:latest
  # Built by deploy/build-image.sh (no registry has it, and the build needs its wheelhouse).
  pull_policy: never
  restart: on-failure
  init: true
  stop_grace_period: 60s
  environment:
    FLEXHIL_EXIT_WITH: supervisor
    FLEXHIL_PROFILE_DIR: /etc/flexhil/profiles
    # Not yet in compose (issue 15/18): the containers get no certificates or MAVLink key, so
    # the hil profiles' mTLS and signing defaults are switched off here; the compose network
    # is the trust boundary. `flexhil up` keeps the profiles' defaults.
    FLEXHIL_SECURITY__MODE: "off"
    FLEXHIL_MAVLINK_SIGNING__ENABLED: "false"
  volumes:
    - ${FLEXHIL_PROFILE_DIR:-./common/data/profiles}:/etc/flexhil/profiles:ro
  # What a service writes under runs/ (the mapper's snapshots and journal) starts empty with
  # every `up`: compose restarts the same containers, and a mapper resuming the previous run's
  # map would end the next exploration at once.  (A mapper restarted mid-run also starts empty,
  # where `flexhil up` keeps its journal: see the README.)
  tmpfs:
    - /app/runs:uid=1000,gid=1000
  depends_on:
    zenoh-router:
      condition: service_healthy

x-host-network: &host-network
  <<: *flexhil
  network_mode: host
  extra_hosts:
    - "zenoh-router:127.0.0.1"

# Service healthchecks: 10 s apart (a check costs ~0.1 s of CPU), ~2 min to come up.
x-health: &health
  interval: 10s
  timeout: 10s
  retries: 3
  start_period: 120s

services:
  zenoh-router:
    <<: *flexhil
    depends_on: []
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"
    healthcheck:
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/127.0.0.1:7447"]
      interval: 3s
      timeout: 10s
      retries: 5
      start_period: 30s

  # In autonomous it stands in for the VLP-16 (packets to the lidar container's published
  # port 2368) and the flight controller (MAVLink to the onboard) only.
  world:
    <<: *host-network
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["world", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client",
              "--speed", "${FLEXHIL_SPEED:-2}"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "world"]

  # The VLP-16 driver: the sensor sends its UDP data packets to the host's port 2368.
  lidar:
    <<: *flexhil
    profiles: [autonomous]
    ports:
      - "2368:2368/udp"
    command: ["lidar", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "lidar"]

  mocap:
    <<: *host-network
    profiles: [hil, hil-slam]
    command: ["mocap", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "mocap"]

  labsim:
    <<: *host-network
    profiles: [hil, hil-slam]
    command: ["labsim", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "labsim"]

  mapper:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["mapper", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "mapper"]

  explorer:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["explorer", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "explorer"]

  global_planner:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["global_planner", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "global_planner"]

  local_planner:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["local_planner", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "local_planner"]

  onboard:
    <<: *host-network
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["onboard", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "onboard"]

  slam:
    <<: *flexhil
    profiles: [sim-slam, hil-slam, autonomous]
    command: ["slam", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "slam"]

  # The mission driver (`flexhil mission`, the supervisor's mission code without its process
  # management): waits for the profile's services, flies, records, writes the run directory.
  mission:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    restart: "no"
    user: "${FLEXHIL_UID:-1000}:${FLEXHIL_GID:-1000}"
    environment:
      FLEXHIL_PROFILE_DIR: /etc/flexhil/profiles
      FLEXHIL_SECURITY__MODE: "off"
      FLEXHIL_MAVLINK_SIGNING__ENABLED: "false"
    command: ["mission", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--log-level", "INFO"]
    volumes:
      - ${FLEXHIL_RUNS_DIR:-./runs}:/app/runs
      - ${FLEXHIL_PROFILE_DIR:-./common/data/profiles}:/etc/flexhil/profiles:ro
    tmpfs: []
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "--connect", "tcp/zenoh-router:7447",
             "--service", "supervisor"]
    # The services every profile runs; the mission itself waits for the rest of its profile's.
    depends_on:
      zenoh-router: {condition: service_healthy}
      world: {condition: service_healthy}
      mapper: {condition: service_healthy}
      explorer: {condition: service_healthy}
      global_planner: {condition: service_healthy}
      local_planner: {condition: service_healthy}
      onboard: {condition: service_healthy}
