#!/usr/bin/env bash
# docs/images/view.png: the page of `fmatch view` for two of the example meshes, shot in headless
# Chromium (Debian: apt-get install chromium). FMATCH overrides the command (default: fmatch),
# SELECT the vertex of A marked on the picture.
set -euo pipefail
cd "$(dirname "$0")/.."
FMATCH="${FMATCH:-fmatch}"
CHROMIUM="${CHROMIUM:-chromium}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
a=examples/meshes/human_rest_3k.obj
b=examples/meshes/human_fight01_3k.obj
$FMATCH match "$a" "$b" -o "$tmp/m.txt" --both -q
$FMATCH view "$a" "$b" "$tmp/m.txt" --map-ba "$tmp/m_ba.txt" --gt identity -o "$tmp/page.html" -q
mkdir -p docs/images
"$CHROMIUM" --headless=new --no-sandbox --use-gl=swiftshader --enable-unsafe-swiftshader --disable-gpu-sandbox \
    --no-first-run --disable-background-networking --disable-component-update --disable-sync --hide-scrollbars \
    --user-data-dir="$tmp/profile" --window-size=1100,520 --virtual-time-budget=8000 \
    --screenshot="$PWD/docs/images/view.png" "file://$tmp/page.html#select=${SELECT:-1821}" 2>/dev/null
ls -l docs/images/view.png
