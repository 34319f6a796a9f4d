#!/usr/bin/env bash
# Run a command with Debian's headless Chromium and its WebDriver available (for the web-page test,
# tests/test_server_web.py, which drives it with selenium). Installs `chromium` and `chromium-driver`
# from Debian's packages when they are missing; in CI a missing browser is an error, not a skip.
set -uo pipefail
cd "$(dirname "$0")/.."

if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  echo "with-chromium: chromium or chromedriver not found; installing Debian's chromium and chromium-driver" >&2
  if command -v apt-get >/dev/null; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null) \
      || echo "with-chromium: apt-get install chromium chromium-driver failed" >&2
  fi
fi
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  if [ "${CI:-}" = "true" ]; then
    echo "with-chromium: no chromium in CI; refusing to skip the browser test" >&2
    exit 1
  fi
  echo "with-chromium: no chromium; the browser test will skip" >&2
fi
exec "$@"
