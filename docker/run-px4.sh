#!/bin/sh
# Start a PX4 SITL build against an external simulator (the tiltsil bridge).
#   PX4_BUILD        build directory (contains bin/px4, etc/, rootfs/)
#   PX4_SIM_MODEL    tiltsil_<config name>, selects etc/init.d-posix/airframes/NNNN_tiltsil_<name>
#   PX4_SIM_HOSTNAME host of the bridge (PX4 connects to it on TCP 4560 + instance)
#   TILTSIL_AIRFRAMES optional directory whose *_tiltsil_* SITL airframes are copied in first
set -e
: "${PX4_BUILD:?set PX4_BUILD to the px4_sitl_default build directory}"
: "${PX4_SIM_MODEL:=tiltsil_paper_pil}"
export PX4_SIM_MODEL
if [ -n "${TILTSIL_AIRFRAMES}" ]; then
    for f in "${TILTSIL_AIRFRAMES}"/*_tiltsil_*; do
        case "$f" in *.hil) ;; *) cp "$f" "${PX4_BUILD}/etc/init.d-posix/airframes/" ;; esac
    done
fi
mkdir -p "${PX4_BUILD}/rootfs"
cd "${PX4_BUILD}/rootfs"
rm -f parameters*.bson dataman   # fresh parameters: the airframe's defaults apply
exec ../bin/px4 -d
