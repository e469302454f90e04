# Sourced by .ci/run, .ci/lock, .ci/wheel-check and .ci/minimums: what CI installs, from where.
# To add an extra to CI (e.g. a `bench` extra with jax), add it to CI_EXTRAS and run .ci/lock.

# shellcheck disable=SC2034  # used by the scripts that source this file
CI_EXTRAS="test,bench,ray,tune,cluster"   # nhstab's extras that CI installs (comma-separated)
CI_TOOLS="build"                   # tools CI installs beside them (python -m build)
LOCK=requirements/lock.txt         # the exact set CI installs (.ci/lock writes it)
MINIMUMS=requirements/minimums.txt # the lowest versions pyproject.toml allows (tested)
# The Python versions CI tests: the full suite and the lower bounds on the first, the built
# wheel (reproduce + a sweep) on each. README's Quick start and requires-python say the same
# (tests/test_packaging.py checks).
CI_PYTHONS="3.11 3.12 3.13"
# The fast subset the lower-bound environment runs (pytest arguments: no browser, no slow tests):
FAST_TESTS=(-n 2 -m "not slow" tests/test_store.py tests/test_cli.py tests/test_simulate.py
            tests/test_reports.py tests/test_configs.py tests/test_runner.py)

# step NAME COMMAND...: run COMMAND, then say how long it took (CI's time is limited).
step() {
  local name=$1 t0=$SECONDS
  shift
  echo "== ci step: $name" >&2
  "$@"
  echo "== ci step: $name took $((SECONDS - t0)) s" >&2
}

# ci_python X.Y: the path of a Python X.Y interpreter (on PATH, or one of pyenv's versions).
ci_python() {
  local p
  if p=$(command -v "python$1") && "$p" -c '' 2>/dev/null; then echo "$p"; return; fi
  for p in "$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")"/versions/"$1".*/bin/python"$1"; do
    if [ -x "$p" ]; then echo "$p"; return; fi
  done
  echo "ci: no Python $1 on this machine (CI_PYTHONS in .ci/common.sh)" >&2
  return 1
}
