#!/usr/bin/env bash
# Refresh the three.js files vendored into toothseg_service/viewer/vendor/ from the npm package pinned
# here (package.json + package-lock.json).  To move to another version:
#   (cd tools/viewer && npm install --save-exact three@X.Y.Z) && bash tools/viewer/refresh.sh
# then run tests/service/test_viewer.py (it checks the vendored copies against node_modules).
set -euo pipefail
cd "$(dirname "$0")"
npm ci --no-audit --no-fund --loglevel=error
SRC=node_modules/three
DST=../../toothseg_service/viewer/vendor
mkdir -p "$DST"
cp "$SRC/build/three.module.js" "$SRC/build/three.core.js" "$DST/"
cp "$SRC/LICENSE" "$DST/LICENSE-three.txt"
# The addon imports the bare specifier 'three', which a browser resolves only through an
# import map (an inline script, which the viewer's CSP forbids): point it at the file instead.
sed "s#from 'three';#from './three.module.js';#" "$SRC/examples/jsm/controls/OrbitControls.js" > "$DST/OrbitControls.js"
node -e 'const p=require("./node_modules/three/package.json"); console.log(p.version)' > "$DST/VERSION"
echo "vendored three $(cat "$DST/VERSION") into toothseg_service/viewer/vendor"
