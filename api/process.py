"""One of the API processes of `pano3d serve --api-workers N`, which starts each with this
module's command line and starts one that dies again.

Each process listens on a socket of its own, bound to the service's port with
SO_REUSEPORT, so that on Linux the kernel spreads new connections over the processes.
With one socket shared by all of them, whichever process woke first accepted a whole
burst (asyncio accepts up to the listen backlog per wake-up): 50 keep-alive connections
opened at once were seen split 49 to 1, and the busier process's clients waited twice as
long (docs/benchmarks.md).

    python -m api.process --host H --port P --app api.serve:supervised_app
"""

from __future__ import annotations

import argparse
import socket
import sys

import uvicorn


def reuse_port_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port) with SO_REUSEPORT, not listening yet: uvicorn
    listens on it; `pano3d serve` holds one that never listens, to claim the port."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP by name: asyncio turns Nagle's algorithm off (TCP_NODELAY) only on sockets
    # that say so, and with proto 0 a keep-alive client's every answer waited 40 ms for the
    # delayed ACK of its headers.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((host, port))
    except BaseException:
        sock.close()
        raise
    return sock


def command(host: str, port: int, app: str, log_level: str) -> list[str]:
    """The command line of one API process serving the app factory `app` ("module:function")."""
    args = ["--host", host, "--port", str(port), "--app", app, "--log-level", log_level]
    return [sys.executable, "-m", "api.process", *args]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m api.process", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", required=True)
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--app", required=True, help="the app factory, module:function")
    p.add_argument("--log-level", default="info")
    args = p.parse_args(argv)
    config = uvicorn.Config(
        args.app, factory=True, host=args.host, port=args.port, log_level=args.log_level, timeout_graceful_shutdown=5
    )
    uvicorn.Server(config).run(sockets=[reuse_port_socket(args.host, args.port)])


if __name__ == "__main__":
    main()
