#!/usr/bin/env bash
# Vendors the dashboard's third-party browser code into static/vendor/ from the npm registry, so that the
# pages load nothing from the internet at run time. Needs node and npm; run from anywhere:
#   scripts/vendor.sh
# To move to another uPlot version, change UPLOT_VERSION, run this again and commit static/vendor/.
set -euo pipefail

UPLOT_VERSION="1.6.32"

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/static/vendor"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

(cd "$tmp" && npm pack --silent "uplot@${UPLOT_VERSION}" >/dev/null)
tar -xzf "$tmp"/uplot-"${UPLOT_VERSION}".tgz -C "$tmp"
pkg="$tmp/package"
got="$(node -p "require('$pkg/package.json').version")"
if [ "$got" != "$UPLOT_VERSION" ]; then
  echo "vendor.sh: expected uplot $UPLOT_VERSION, npm gave $got" >&2
  exit 1
fi
licence="$(node -p "require('$pkg/package.json').license")"

rm -rf "$dest/uplot"
mkdir -p "$dest/uplot"
cp "$pkg/dist/uPlot.iife.min.js" "$pkg/dist/uPlot.min.css" "$pkg/LICENSE" "$dest/uplot/"

cat > "$dest/README.md" <<MD
# Vendored browser code

The dashboard loads nothing from the internet: third-party code it uses is copied here.

| package | version | licence | files | from |
|---|---|---|---|---|
| uPlot (npm package \`uplot\`, by Leon Sorokin) | ${UPLOT_VERSION} | ${licence} (\`uplot/LICENSE\`) | \`uplot/uPlot.iife.min.js\`, \`uplot/uPlot.min.css\` | \`npm pack uplot@${UPLOT_VERSION}\`, its \`dist/\` |

Written by \`scripts/vendor.sh\` (pinned version in the script); run it again to refresh these files:

\`\`\`sh
scripts/vendor.sh
\`\`\`
MD

echo "vendored uplot@${UPLOT_VERSION} (${licence}) into static/vendor/uplot/"
