#!/usr/bin/env bash
# Build ArduPilot Rover's SITL simulator (ardurover) from ArduPilot's public repository and
# install it where the SITL tests and docs/hil.md look for it:
#
#   $PREFIX/bin/ardurover
#   $PREFIX/default_params/{rover,motorboat,rover-skid}.parm   (the boat models' SITL defaults)
#
# PREFIX defaults to ${XDG_CACHE_HOME:-~/.cache}/usv-swarm/sitl. Nothing of ArduPilot goes
# into this project's tree. Needs git, a C++ toolchain (g++ or clang) and python3 with venv;
# about 1.5 GB of disk and 30 to 35 min on 2 cores.
#
#   scripts/build-sitl.sh                     # clone ArduPilot at $ARDUPILOT_REF, build, install
#   scripts/build-sitl.sh --source DIR        # build an ArduPilot tree you already have, offline:
#                                             # its submodules as they are (waf --no-submodule-update)
#
# Environment: ARDUPILOT_REPO (default the ArduPilot repository on GitHub), ARDUPILOT_REF
# (a commit, tag or branch; default the commit the project's SITL tests were run on),
# PREFIX, JOBS (default: the number of cores).
set -euo pipefail

ARDUPILOT_REPO=${ARDUPILOT_REPO:-https://github.com/ArduPilot/ardupilot.git}
# ArduPilot master of 2025-09-02 (Rover 4.7.0-dev), which builds and on which tests/test_sitl.py passes.
ARDUPILOT_REF=${ARDUPILOT_REF:-2b1ddbbeb318f639525071a36e45319436b8a440}
PREFIX=${PREFIX:-${XDG_CACHE_HOME:-$HOME/.cache}/usv-swarm/sitl}
JOBS=${JOBS:-$(nproc)}
WORK=${WORK:-$PREFIX/src}

source_dir=""
while [ $# -gt 0 ]; do
    case "$1" in
        --source)
            if [ $# -lt 2 ] || [ ! -d "$2" ]; then
                echo "error: --source needs the folder of an ArduPilot tree (got '${2:-nothing}')" >&2; exit 2
            fi
            source_dir=$(cd "$2" && pwd); shift 2 ;;
        -h|--help) sed -n '2,18p' "$0"; exit 0 ;;
        *) echo "error: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

if [ -z "$source_dir" ]; then
    source_dir=$WORK/ardupilot
    if [ ! -d "$source_dir/.git" ]; then
        mkdir -p "$source_dir"
        git -C "$source_dir" init -q
        git -C "$source_dir" remote add origin "$ARDUPILOT_REPO"
    fi
    echo "fetching $ARDUPILOT_REPO at $ARDUPILOT_REF into $source_dir"
    git -C "$source_dir" fetch -q --depth 1 origin "$ARDUPILOT_REF"
    git -C "$source_dir" checkout -q FETCH_HEAD
    # waf, mavlink, littlefs and DroneCAN's four are what the SITL build needs.
    git -C "$source_dir" submodule update -q --init --recursive --depth 1
fi

# waf's Python dependencies in a venv of their own: the project's environment stays as it is. The
# venv is made beside its place and moved there only once pip succeeded: a failed install leaves
# nothing that a later run would trust.
venv=$PREFIX/venv
if [ ! -x "$venv/bin/python" ]; then
    rm -rf "$venv.partial"
    python3 -m venv "$venv.partial"
    "$venv.partial/bin/python" -m pip install -q empy==3.3.4 pexpect future lxml pymavlink
    rm -rf "$venv"
    mv "$venv.partial" "$venv"
fi

cd "$source_dir"
# Lua scripting and networking are not needed by a boat's SITL (waf spells these options so).
# --no-submodule-update: the submodules are checked out above (or are the given tree's); waf would
# otherwise update them, gtest included, over the network.
"$venv/bin/python" ./waf configure --board sitl --disable-SCRIPTING --disable-Networking --no-submodule-update
"$venv/bin/python" ./waf rover -j"$JOBS"

mkdir -p "$PREFIX/bin" "$PREFIX/default_params"
install -m 0755 build/sitl/bin/ardurover "$PREFIX/bin/ardurover"
for params in rover motorboat rover-skid; do
    install -m 0644 "Tools/autotest/default_params/$params.parm" "$PREFIX/default_params/"
done
echo "installed $PREFIX/bin/ardurover"
echo "run the SITL tests with: USV_SWARM_ARDUROVER=$PREFIX/bin/ardurover python3 -m pytest tests/test_sitl.py"
