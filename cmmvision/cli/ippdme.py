"""I++ DME commands: ``cmmvision serve`` (the virtual CMM)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import click

from cmmvision.cli import pass_console
from cmmvision.cli.console import Console
from cmmvision.exceptions import InputError


@click.command()
@click.option("--scene", "scene_path", type=click.Path(path_type=Path), default=None,
              help="scene.toml (or its folder): objects to probe and to crash into, the "
                   "machine (travel, home) and the probe.  Without it: a bare machine.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on (127.0.0.1: this computer only).")
@click.option("--port", default=1294, show_default=True, type=int,
              help="TCP port (0 picks a free one).")
@click.option("--speed-factor", default=1.0, show_default=True, type=float,
              help="Simulated seconds per real second (10: motion 10 times faster).")
@click.option("--probing", type=click.Choice(["scene", "nominal"]), default="scene",
              show_default=True,
              help="PtMeas contact on the scene's geometry, or at the nominal point.")
@click.option("--connections", default=0, show_default=True, type=int,
              help="Exit after serving this many client connections (0: run until Ctrl-C).")
@pass_console
def serve(console: Console, scene_path: Path | None, host: str, port: int,
          speed_factor: float, probing: str, connections: int) -> int:
    """Run the virtual CMM: an I++ DME server with a simulated bridge CMM.

    Moves take real (scaled) time, PtMeas probes the scene's geometry, and a
    move that hits the scene stops at the contact with error 2504 Collision.
    """
    from cmmvision.ippdme.server import IppServer
    from cmmvision.ippdme.simulator import VirtualCMM

    if not (speed_factor > 0 and speed_factor < 1e6):
        raise InputError(f"--speed-factor {speed_factor}", where="--speed-factor",
                         expected="a number > 0")
    if not 0 <= port <= 65535:
        raise InputError(f"--port {port}", where="--port", expected="0..65535")
    if connections < 0:
        raise InputError(f"--connections {connections}", where="--connections",
                         expected="0 or more")
    scene = None
    if scene_path is not None:
        from cmmvision.collision.scene import load_scene

        scene = load_scene(scene_path)
    cmm = VirtualCMM(scene, speed_factor=speed_factor, probing=probing)
    server = IppServer(cmm)

    async def main() -> None:
        try:
            tcp = await server.serve_tcp(host, port)
        except OSError as exc:
            raise InputError(f"cannot listen on {host}:{port} ({exc.strerror or exc})",
                             where="--host/--port", expected="a free local port") from None
        from cmmvision.ippdme.transport import server_address

        h, p = server_address(tcp)
        what = f"scene {scene.path}" if scene is not None and scene.path else "no scene"
        console.info(f"virtual CMM listening on {h}:{p} ({what}, machine "
                     f"{cmm.machine.name}, speed factor {speed_factor:g})")
        async with tcp:
            while connections == 0 or server.connections < connections or server.connected:
                await asyncio.sleep(0.05)

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        console.info("stopped")
    return 0
