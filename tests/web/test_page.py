"""The page in headless Chromium without a swarm: read-only by default (no controls), the
map drawn offline from the mission alone, a basemap from a local tile server when
`--tiles` names one (the only requests besides the server's own), and a token in the
page's URL carried to the API."""

from __future__ import annotations

import asyncio
import base64

import pytest

from geo.mission import loads_mission
from swarm_companion.web.server import WebServer
from tests.web.cdp import Browser
from tests.web.test_server import MISSION

pytestmark = pytest.mark.timeout(120)

PNG = base64.b64decode(  # 1 x 1 grey pixel
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAAAAAA6fptVAAAACklEQVR4nGNoAAAAggCBd81ytgAAAABJRU5ErkJggg=="
)


async def tile_server(requests: list[str]):
    async def handle(reader, writer):
        line = (await reader.readuntil(b"\r\n\r\n")).split(b" ")[1].decode()
        requests.append(line)
        writer.write(
            b"HTTP/1.1 200 OK\r\nContent-Type: image/png\r\nContent-Length: %d\r\n"
            b"Connection: close\r\n\r\n" % len(PNG) + PNG
        )
        await writer.drain()
        writer.close()

    return await asyncio.start_server(handle, "127.0.0.1", 0)


async def test_read_only_page_draws_the_mission_offline_and_tiles_from_a_local_server(
    artefacts, chromium
):
    requests: list[str] = []
    tiles = await tile_server(requests)
    port = tiles.sockets[0].getsockname()[1]
    srv = WebServer(  # with a token: the page passes the one in its URL to the API
        "127.0.0.1",
        0,
        token="a-token-for-the-page-test",
        tiles=f"http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png",
    )
    await srv.start()
    srv.view.set_mission(loads_mission(MISSION, source="m.toml", files=False))
    try:
        async with Browser() as page:
            assert "?token=" in srv.url
            await page.goto(srv.url)
            await page.wait_for("swarmView.mission && swarmView.mission.id === 'web-test'")
            assert await page.eval("document.getElementById('controls').hidden")
            assert await page.eval("document.getElementById('mode-badge').textContent") == (
                "read-only"
            )
            await page.wait_for("swarmView.tileLoads > 0", 20, "a tile drawn")
            zooms = {int(r.split("/")[1]) for r in requests}
            assert zooms and all(15 <= z <= 20 for z in zooms), requests  # a ~200 m area
            # the page never asks the server to start or abort: the buttons are not there
            assert await page.eval("document.querySelectorAll('button.abort-one').length") == 0
            await page.screenshot(artefacts / "page-read-only-tiles.png")
            assert page.errors == [], page.errors
    finally:
        await srv.close()
        tiles.close()
