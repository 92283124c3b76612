# flexhil in containers: one container per service, all from one image (deploy/Dockerfile),
# a Zenoh router, and one compose profile per configuration (common/data/profiles/*.yaml).
#
#   FLEXHIL_PROFILE=sim docker compose --profile sim up --build
#   FLEXHIL_PROFILE=hil docker compose --profile hil up
#
# Use the same name for FLEXHIL_PROFILE (the flexhil profile every service loads) and the
# compose --profile (which containers start). Outputs land in ./runs on the host.
#
# Networking: the router publishes 7447 on the host so an onboard computer on the lab network
# reaches it (flexhil deploy onboard --ground-router tcp/<this host>:7447). Containers that speak
# UDP to lab hardware use the host network: mocap (NatNet multicast from Motive), labsim (its
# NatNet and MAVLink stand-ins), world (the simulated autopilot's MAVLink endpoint) and onboard
# (MAVLink to the autopilot); they reach the router through the published port, so every service
# connects to tcp/zenoh-router:7447 alike.

x-flexhil: &flexhil
  image: flexhil:latest
  build:
    context: .
    dockerfile: deploy/Dockerfile
  restart: on-failure
  init: true
  stop_grace_period: 60s
  environment:
    PYTHONUNBUFFERED: "1"
  volumes:
    - ./runs:/app/runs
    - ./common/data/profiles:/app/common/data/profiles:ro
  depends_on:
    - zenoh-router

x-host-network: &host-network
  <<: *flexhil
  network_mode: host
  extra_hosts:
    - "zenoh-router:127.0.0.1"

services:
  zenoh-router:
    image: flexhil:latest
    build:
      context: .
      dockerfile: deploy/Dockerfile
    restart: on-failure
    init: true
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"

  world:
    <<: *host-network
    profiles: [sim, sim-slam, hil, hil-slam]
    command: ["world", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  # The VLP-16 driver: the sensor sends its UDP data packets to the host's port 2368.
  lidar:
    <<: *flexhil
    profiles: [autonomous]
    ports:
      - "2368:2368/udp"
    command: ["lidar", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  mocap:
    <<: *host-network
    profiles: [hil, hil-slam]
    command: ["mocap", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  labsim:
    <<: *host-network
    profiles: [hil, hil-slam]
    command: ["labsim", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  mapper:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["mapper", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  explorer:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["explorer", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  global_planner:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["global_planner", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  local_planner:
    <<: *flexhil
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["local_planner", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  onboard:
    <<: *host-network
    profiles: [sim, sim-slam, hil, hil-slam, autonomous]
    command: ["onboard", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]

  slam:
    <<: *flexhil
    profiles: [sim-slam, hil-slam, autonomous]
    command: ["slam", "--profile", "${FLEXHIL_PROFILE:-sim}",
              "--connect", "tcp/zenoh-router:7447", "--mode", "client"]
