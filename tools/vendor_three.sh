#!/usr/bin/env bash
# Re-vendor the pinned three.js build used by `fmatch view` (src/fmatch_cli/outputs/web/).
# Needs npm (only for this script; users of fmatch never need it). Usage: tools/vendor_three.sh [VERSION]
# The version must ship build/three.module.min.js as one self-contained ES module
# (three.js 0.171 and later split it into several files).
set -euo pipefail
VERSION="${1:-0.170.0}"
DEST="$(cd "$(dirname "$0")/.." && pwd)/src/fmatch_cli/outputs/web"
SCRATCH="$(mktemp -d)"
trap 'rm -rf "$SCRATCH"' EXIT
(cd "$SCRATCH" && npm pack --silent "three@$VERSION" >/dev/null && tar xzf "three-$VERSION.tgz")
PKG="$SCRATCH/package"
if grep -q 'from"\./' "$PKG/build/three.module.min.js"; then
    echo "three@$VERSION: build/three.module.min.js imports other files; pick a version <= 0.170" >&2
    exit 1
fi
cp "$PKG/build/three.module.min.js" "$DEST/three.module.min.js"
cp "$PKG/LICENSE" "$DEST/three.LICENSE"
python3 - "$DEST" "$VERSION" <<'PY'
import hashlib, sys
dest, version = sys.argv[1], sys.argv[2]
sha = hashlib.sha256(open(f"{dest}/three.module.min.js", "rb").read()).hexdigest()
open(f"{dest}/three.VERSION", "w").write(f"three {version}\nfile build/three.module.min.js\nsha256 {sha}\nlicence MIT (three.LICENSE)\n")
print(f"vendored three@{version} into {dest} (sha256 {sha})")
PY
