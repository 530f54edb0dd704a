#!/usr/bin/env bash
# Install Debian's chromium for tests/service/test_browser.py (headless). Idempotent and
# quick when it is already there; never fatal for the rest of CI: the browser
# test skips cleanly when no chromium binary is found.
set -u
if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
    echo "install-browser: chromium already installed ($(command -v chromium || command -v chromium-browser))"
    exit 0
fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "install-browser: not root or no apt-get; the browser test will be skipped" >&2
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
for attempt in 1 2; do
    if apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null; then
        echo "install-browser: installed $(chromium --version 2>/dev/null)"
        exit 0
    fi
    echo "install-browser: attempt $attempt failed" >&2
    sleep 3
done
echo "install-browser: could not install chromium; the browser test will be skipped" >&2
exit 0
