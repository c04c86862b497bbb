# PX4 SITL v1.15 with the tiltsil airframes, to run against `tiltsil bridge`.
#   docker build -f docker/px4.Dockerfile -t tiltsil-px4 .      (from the repository root)
# Builds PX4 from source (20-40 min). To use your own build instead, see compose.yaml
# (service px4-local).
FROM px4io/px4-dev-simulation-jammy

ARG PX4_REF=v1.15.4
RUN git clone --depth 1 --branch ${PX4_REF} --recurse-submodules --shallow-submodules \
        https://github.com/PX4/PX4-Autopilot.git /opt/PX4-Autopilot
WORKDIR /opt/PX4-Autopilot
# SITL airframes live in ROMFS/px4fmu_common/init.d-posix/airframes and are copied into the
# build's etc/ at build time; copying into both keeps them across rebuilds.
COPY bridge/airframes/ /tmp/tiltsil-airframes/
RUN for f in /tmp/tiltsil-airframes/*; do case "$f" in *.hil) ;; *) cp "$f" ROMFS/px4fmu_common/init.d-posix/airframes/ ;; esac; done \
 && make px4_sitl_default \
 && cp ROMFS/px4fmu_common/init.d-posix/airframes/*_tiltsil_* build/px4_sitl_default/etc/init.d-posix/airframes/

COPY docker/run-px4.sh /usr/local/bin/run-px4.sh
ENV PX4_BUILD=/opt/PX4-Autopilot/build/px4_sitl_default
ENTRYPOINT ["/usr/local/bin/run-px4.sh"]
