# tiltsil bridge beside a PX4 SITL v1.15 container.
#   docker compose -f docker/compose.yaml up --build            (PX4 built from source)
#   PX4_BUILD_DIR=$HOME/PX4-Autopilot/build/px4_sitl_default \
#     docker compose -f docker/compose.yaml --profile px4-local up bridge px4-local
#                                                               (your own `make px4_sitl` build)
# VEHICLE selects configs/<VEHICLE>.toml and PX4_SIM_MODEL=tiltsil_<VEHICLE>.
name: tiltsil

services:
  bridge:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: tiltsil
    # inside the compose network the bridge must accept PX4 from another container
    command: >-
      bridge --config configs/${VEHICLE:-paper_pil}.toml
      --link tcp://0.0.0.0:4560 --speed-factor ${SPEED_FACTOR:-1} --json
    stop_signal: SIGTERM
    expose: ["4560"]

  px4:
    build:
      context: ..
      dockerfile: docker/px4.Dockerfile
    image: tiltsil-px4
    depends_on: [bridge]
    environment:
      PX4_SIM_MODEL: tiltsil_${VEHICLE:-paper_pil}
      PX4_SIM_HOSTNAME: bridge          # simulator_mavlink start -h bridge 4560
      PX4_SIM_SPEED_FACTOR: ${SPEED_FACTOR:-1}
    # QGroundControl / MAVSDK: PX4 SITL sends MAVLink to 127.0.0.1 inside this container; publish
    # its ports and set MAV_0_BROADCAST/MAV_1_BROADCAST, or run both services with network_mode: host.
    tty: true

  px4-local:
    profiles: ["px4-local"]
    image: px4io/px4-dev-simulation-jammy
    depends_on: [bridge]
    volumes:
      - ${PX4_BUILD_DIR:-./px4-build-not-set}:/px4-build
      - ../bridge/airframes:/tiltsil-airframes:ro
      - ./run-px4.sh:/usr/local/bin/run-px4.sh:ro
    environment:
      PX4_BUILD: /px4-build
      TILTSIL_AIRFRAMES: /tiltsil-airframes
      PX4_SIM_MODEL: tiltsil_${VEHICLE:-paper_pil}
      PX4_SIM_HOSTNAME: bridge
      PX4_SIM_SPEED_FACTOR: ${SPEED_FACTOR:-1}
    entrypoint: ["/usr/local/bin/run-px4.sh"]
    tty: true
