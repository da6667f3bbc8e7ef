#!/usr/bin/env bash
# Run a command in the hyperkin_ros development environment:
#   scripts/env.sh python -c "import rclpy, hyperkin_msgs.msg"
#   scripts/env.sh hyperkin --help
# It activates .venv (ROS 2 Jazzy from PyPI wheels), points AMENT_PREFIX_PATH and
# CMAKE_PREFIX_PATH at the venv (the pip ROS sets neither), sources the colcon
# workspace (install/setup.bash) and execs its arguments.
# Without arguments it starts an interactive bash in that environment.
set -eo pipefail
# HYPERKIN_ENV_NO_WORKSPACE=1: do not source install/setup.bash (used while building it)
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
if [ ! -x "$VENV/bin/python" ]; then
  echo "scripts/env.sh: $VENV does not exist; run 'make setup' first" >&2
  exit 1
fi

_prepend() {  # _prepend VAR DIR: put DIR first in the colon-separated VAR, once
  local var="$1" dir="$2" cur="${!1:-}"
  case ":$cur:" in *":$dir:"*) ;; *) export "$var=$dir${cur:+:$cur}" ;; esac
}

set +u  # activate and colcon's setup scripts read unset variables
# shellcheck disable=SC1091
source "$VENV/bin/activate"
_prepend AMENT_PREFIX_PATH "$VENV"
_prepend CMAKE_PREFIX_PATH "$VENV"
if [ -z "${HYPERKIN_ENV_NO_WORKSPACE:-}" ] && [ -f "$ROOT/install/setup.bash" ]; then
  # adds install/<pkg> to AMENT_PREFIX_PATH, PYTHONPATH, PATH, LD_LIBRARY_PATH
  # shellcheck disable=SC1091
  source "$ROOT/install/setup.bash"
fi
# colcon's scripts put lib/<pkg> of ament_python packages nowhere on PATH; the
# console scripts are also in .venv/bin (editable install), which stays first.
_prepend PATH "$VENV/bin"

if [ "$#" -eq 0 ]; then
  exec bash -i
fi
exec "$@"
