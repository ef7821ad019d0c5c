#!/usr/bin/env bash
# wheelhouse.sh PYTHON DIR [PYVER]
# Fill DIR with a wheel of every package `make setup` installs (requirements.txt pinned by
# constraints.txt, dependencies included) plus pip, using PYTHON's pip and hence the host's
# pip configuration (index, certificates): the image build then installs offline from DIR.
# PYVER (e.g. 3.12): the base image's Python when it is not PYTHON's; its binary wheels are
# downloaded for that version next to the pure-Python ones.
set -euo pipefail
arch=$(uname -m)
py=$1 dir=$2 pyver=${3:-}
cd "$(dirname "$0")/.."
mkdir -p "$dir"
quiet=(-qq --disable-pip-version-check)
# sdists (empy) become wheels here, once: the image needs no compiler and no build backend
"$py" -m pip wheel "${quiet[@]}" -w "$dir" -r requirements.txt -c constraints.txt
"$py" -m pip download "${quiet[@]}" --no-deps -d "$dir" "pip==$("$py" -m pip --version | cut -d' ' -f2)"
if [ -n "$pyver" ] && [ "$pyver" != "$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')" ]; then
  "$py" -m pip download "${quiet[@]}" -d "$dir" --find-links "$dir" --only-binary=:all: \
      --python-version "$pyver" --implementation cp \
      --platform "manylinux_2_39_$arch" --platform "manylinux_2_28_$arch" --platform "manylinux2014_$arch" \
      -r requirements.txt -c constraints.txt
fi
echo "wheelhouse $dir: $(ls "$dir" | wc -l) files, $(du -sh "$dir" | cut -f1)"
