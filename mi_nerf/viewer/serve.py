"""``mi-nerf view RUN``: open the viewer's web server and render for it until Ctrl-C.

The address is checked before viser starts (viser itself would quietly move to the next
free port): a host that does not resolve, or a port already bound, is a one-line UserError.
The default host is 127.0.0.1, reachable from this machine only; another address must be
asked for with ``--host``. This module imports neither viser nor Dr.Jit until it serves (the
command line reads its defaults while building its parser).
"""

from __future__ import annotations

import signal
import socket
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from mi_nerf.errors import UserError

if TYPE_CHECKING:
    from mi_nerf.viewer import session

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
DEFAULT_SHARE = 0.2  # of the training's time that train --view may spend rendering
IDLE_WAIT = 0.05  # seconds the render loop sleeps when no tab needs a frame


def check_address(host: str, port: int) -> None:
    """Refuse (UserError) an address the viewer cannot listen on: an unknown host, a port out
    of range or already in use."""
    if not 0 < port < 65536:
        raise UserError(f"--port {port}: a port is a number from 1 to 65535")
    try:
        family, kind, protocol, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except (socket.gaierror, UnicodeError) as error:
        raise UserError(f"--host {host}: not an address of this machine ({error})") from None
    probe = socket.socket(family, kind, protocol)
    probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will: closed connections don't count
    try:
        probe.bind(address)
    except OSError as error:
        taken = error.errno in (98, 48)  # EADDRINUSE on Linux, macOS
        raise UserError(f"{host}:{port}: the port is in use; pass another --port" if taken else
                        f"--host {host}: cannot listen there ({error.strerror or error})") from None
    finally:
        probe.close()


def open_server(host: str, port: int):
    """A viser server listening on ``host``:``port`` (checked first, :func:`check_address`)."""
    import viser

    check_address(host, port)
    server = viser.ViserServer(host=host, port=port, label="mi-nerf", verbose=False)
    if server.get_port() != port:  # another process took the port between the check and viser
        server.stop()
        raise UserError(f"{host}:{port}: the port is in use; pass another --port")
    return server


def announce(host: str, port: int) -> None:
    """Say where the viewer is, and that 127.0.0.1 is this machine only."""
    if host == DEFAULT_HOST:
        where = "this machine only; --host ADDRESS serves another interface"
    elif host in ("0.0.0.0", "::"):
        where = "every network interface of this machine: anyone who can reach it sees the run"
    else:
        where = f"whoever can reach {host}"
    print(f"viewer at http://{host}:{port} ({where}); Ctrl-C stops it", flush=True)


def run_source(run: str | Path) -> session.Source:
    """The session source of a trained run folder: its model, render chunk, dataset cameras
    and mesh (``RUN/mesh.ply``, else the only ``.ply`` in the folder, when present)."""
    from mi_nerf.data import splits
    from mi_nerf.geometry import ply
    from mi_nerf.training import checkpoint
    from mi_nerf.viewer import session

    model, config, dataset = checkpoint.load_trained_model(run)
    meshes = sorted(Path(run).glob("*.ply"))
    chosen = Path(run) / "mesh.ply" if (Path(run) / "mesh.ply").is_file() else meshes[0] if len(meshes) == 1 else None
    mesh = ply.read(chosen) if chosen is not None else None
    return session.Source(model, *frame_chunks(config), session.dataset_cameras(dataset), mesh,
                          (splits.read_info(dataset) or {}).get("up_axis", "z"))


def frame_chunks(config) -> tuple[int, int]:
    """(the chunk ``mi-nerf render`` uses, the chunk of the viewer's other frames): the first is
    :func:`mi_nerf.memory.render_chunk` of the run's configuration; the second the same with the
    configuration's default chunk where the run asks for less (the tiny preset's 1024 rays pay
    a chunk's fixed cost hundreds of times per frame)."""
    from mi_nerf import config as configuration
    from mi_nerf import memory

    default = configuration.TrainConfig().chunk
    wider = configuration.replace(config, chunk=max(config.chunk, default))
    return memory.render_chunk(config), memory.render_chunk(wider)


def serve(source: session.Source, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
    """Serve ``source`` and render on this thread until Ctrl-C (SIGINT); the port is released on
    return. SIGINT is handled here whatever the process inherited: a job that a script starts in
    the background begins with SIGINT ignored, and Python then installs no handler of its own."""
    from mi_nerf.viewer import session

    server = open_server(host, port)
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        viewer = session.Session(server, source)
        announce(host, port)
        while True:
            if not viewer.render_next():
                viewer.wake.wait(IDLE_WAIT)
                viewer.wake.clear()
    except KeyboardInterrupt:
        print("viewer stopped", file=sys.stderr)
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        server.stop()
