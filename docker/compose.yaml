# tiltsil's image beside a PX4 SITL v1.15 container, and a mission flown through them.
#   docker compose -f docker/compose.yaml up --build            (PX4 built from source)
#   docker compose -f docker/compose.yaml run --rm mission      (fly again, results in docker/runs/)
#   PX4_BUILD_DIR=$HOME/PX4-Autopilot/build/px4_sitl_default \
#     docker compose -f docker/compose.yaml --profile px4-local up bridge px4-local
#                                                               (your own `make px4_sitl` build)
# VEHICLE selects the shipped vehicle config <VEHICLE> and PX4_SIM_MODEL=tiltsil_<VEHICLE>;
# MISSION a shipped mission (missions/paper/<MISSION>.toml) or a path inside the image.
# Every `command:` here is checked against tiltsil's own argument parser (tests/test_docker_static.py).
name: tiltsil

services:
  bridge:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: tiltsil
    # inside the compose network the bridge must accept PX4 from another container
    command: >-
      bridge --config ${VEHICLE:-paper_pil}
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
    # QGroundControl: PX4 SITL sends MAVLink to 127.0.0.1 inside this container; the mission
    # service shares this container's network (below), or publish ports and set MAV_*_BROADCAST.
    volumes:
      - px4-logs:/opt/PX4-Autopilot/build/px4_sitl_default/rootfs/log   # PX4's ULogs of the flights
    tty: true

  mission:
    # one-shot: fly the mission over MAVLink against the PX4 above, write the MCAP + summary, exit
    image: tiltsil
    depends_on: [px4]
    network_mode: "service:px4"         # PX4's offboard link is UDP 127.0.0.1:14540 in its container
    restart: "no"
    command: >-
      mission run ${MISSION:-pil_beta61} --connect udpin://0.0.0.0:14540
      --speed-factor ${SPEED_FACTOR:-1} --connect-timeout 120 --out /runs/${MISSION:-pil_beta61} --json
    volumes:
      - ./runs:/runs

  replay:
    # one-shot, after a flight: check PX4's ULog of it against the vehicle (tiltsil replay)
    profiles: ["replay"]
    image: tiltsil
    restart: "no"
    entrypoint: ["sh", "-c", "for f in /px4-logs/*/*.ulg; do tiltsil replay \"$$f\" --config ${VEHICLE:-paper_pil} --out /runs/ulog --json; done"]
    volumes:
      - px4-logs:/px4-logs:ro
      - ./runs:/runs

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

volumes:
  px4-logs: {}
