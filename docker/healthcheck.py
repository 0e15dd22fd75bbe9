"""Container health probe: exit 0 when the service answers ``GET /healthz`` with 200, 1 otherwise.

Runs with the image's Python (no curl in the image). It asks the address the service listens on, read from the
same ``GSDT_HOST``/``GSDT_PORT`` variables, with a wildcard bind (0.0.0.0, ::) asked on loopback. The probe
routes need no API key.
"""

from __future__ import annotations

import os
import sys
import urllib.request

WILDCARDS = {"", "0.0.0.0", "::", "[::]"}


def probe_url() -> str:
    host = os.environ.get("GSDT_HOST", "0.0.0.0").strip()
    port = os.environ.get("GSDT_PORT", "8000").strip() or "8000"
    if host in WILDCARDS:
        host = "127.0.0.1"
    elif ":" in host and not host.startswith("["):
        host = f"[{host}]"  # an IPv6 address
    return f"http://{host}:{port}/healthz"


def main() -> int:
    url = probe_url()
    try:
        with urllib.request.urlopen(url, timeout=float(os.environ.get("GSDT_HEALTHCHECK_TIMEOUT_S", "3"))) as r:
            ok = r.status == 200
    except OSError as exc:  # URLError, HTTPError, timeouts and refused connections are all OSErrors
        print(f"unhealthy: {url}: {exc}", file=sys.stderr)
        return 1
    print(f"healthy: {url}" if ok else f"unhealthy: {url}: HTTP {r.status}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
