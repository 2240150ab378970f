"""The web console in a real browser: Debian's Chromium, headless, driven by Playwright, against a
real ``sparsebtf serve``. Upload through the page, watch the job succeed, open the viewer, change
the direction and the exposure, and read the page's pixels. No JavaScript error may reach the
console. Screenshots of each step go to the test's folder."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from .service_helpers import Service

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    assert CHROMIUM, (
        "the console tests need Debian's chromium (make test installs it as root: apt-get install chromium)"
    )
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture
def material(tmp_path) -> Path:
    """A 12 x 12 fabric at 12 x 12 directions (two rings)."""
    from sparsebtf.cli import parse_sampling
    from sparsebtf.formats import write
    from sparsebtf.synth import SynthSource

    ds = parse_sampling("rings:20/60:6/6")
    return write(SynthSource("fabric", 12, ds, ds, seed=3), tmp_path / "fabric.btf")


def pixels(page, canvas: str) -> np.ndarray:
    """The canvas's RGBA pixels as the page drew them."""
    data = page.evaluate(
        """(id) => { const c = document.getElementById(id);
                     return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data); }""",
        canvas,
    )
    return np.array(data, np.uint8).reshape(-1, 4)


def wait_painted(page, before: int) -> None:
    page.wait_for_function(
        "(n) => window.sbtf.state.seq > n && window.sbtf.state.images.dec", arg=before, timeout=60000
    )
    page.wait_for_timeout(300)


@pytest.mark.parametrize("token", [None, "s3cret"])
def test_console_upload_compress_view(browser, material, tmp_path, token):
    env = {"SPARSEBTF_TOKEN": token} if token else {}
    svc = Service(tmp_path / "data", **env).start()
    errors: list[str] = []
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    shots = tmp_path / "screenshots"
    shots.mkdir()
    try:
        page.goto(svc.url + "/")
        if token:
            page.fill("#token", token)
            page.dispatch_event("#token", "change")
        page.set_input_files("#file", str(material))
        page.wait_for_selector("#upload-list tbody tr:has-text('ready')", timeout=60000)
        assert "fabric.btf: ready" in page.inner_text("#upload-status")
        page.screenshot(path=shots / "1-upload.png", full_page=True)

        # A lossless job: every coefficient kept (12 x 12 directions, 10 x 10 patches).
        page.fill("#job-form [name=tau]", "14400")
        page.fill("#job-form [name=eps]", "0")
        page.select_option("#job-form [name=normalise]", "off")
        page.select_option("#job-form [name=backend]", "numpy")
        page.click("#job-form summary")
        page.fill("#job-form [name=dictionaries]", "1")
        page.fill("#job-form [name=samples]", "1")
        page.fill("#job-form [name=max_outer]", "1")
        page.select_option("#job-form [name=allocate]", "patch")
        page.click("#job-form button[type=submit]")
        page.wait_for_selector("#job-list tr[data-state=succeeded]", timeout=180000)
        page.screenshot(path=shots / "2-jobs.png", full_page=True)

        seq = page.evaluate("window.sbtf.state.seq")
        page.click("#job-list tr[data-state=succeeded] button:has-text('open')")
        wait_painted(page, seq)
        assert page.inner_text("#metrics").count("MSE") >= 1
        page.screenshot(path=shots / "3-viewer.png", full_page=True)
        first = pixels(page, "view-a")
        assert first[:, :3].max() > 0 and first[:, :3].std() > 0, "the decoded image is blank"

        # Another light direction: a drag across the light hemisphere ends at the rim.
        seq = page.evaluate("window.sbtf.state.seq")
        page.locator("#pick-light").scroll_into_view_if_needed()
        box = page.locator("#pick-light").bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.down()
        page.mouse.move(box["x"] + box["width"] * 0.9, box["y"] + box["height"] / 2, steps=4)
        page.mouse.up()
        wait_painted(page, seq)
        moved = pixels(page, "view-a")
        assert np.abs(moved.astype(int) - first.astype(int)).max() > 0, "the image did not change with the direction"
        assert page.evaluate("window.sbtf.state.light.theta") > 60

        page.fill("#exposure", "2")
        page.dispatch_event("#exposure", "input")
        brighter = pixels(page, "view-a")
        assert brighter[:, :3].astype(int).sum() > moved[:, :3].astype(int).sum()
        page.screenshot(path=shots / "4-exposure.png", full_page=True)

        seq = page.evaluate("window.sbtf.state.seq")
        page.select_option("#mode", "difference")
        wait_painted(page, seq)
        diff = pixels(page, "view-a")
        assert diff[:, :3].max() <= 2, f"the difference of a lossless archive is not black ({diff[:, :3].max()})"
        assert "full scale" in page.inner_text("#caption-a")
        page.screenshot(path=shots / "5-difference.png", full_page=True)

        page.click("#view-a", position={"x": 3, "y": 3})
        page.wait_for_selector("#texel:not([hidden])", timeout=30000)
        assert pixels(page, "texel-table")[:, :3].max() > 0
        page.screenshot(path=shots / "6-texel.png", full_page=True)

        with page.expect_download() as dl:
            page.click("[data-download=archive]")
        assert dl.value.path().read_bytes()[:4] == b"SBTF"
        time.sleep(0.2)
    finally:
        page.close()
        svc.stop()
    assert not errors, errors


def test_console_resumes_an_upload_from_the_servers_offset(browser, material, tmp_path):
    """An upload a reload interrupted: the page finds it by the file and sends only the rest."""
    import hashlib

    import httpx

    data = material.read_bytes()
    svc = Service(tmp_path / "data").start()
    errors: list[str] = []
    page = browser.new_page()
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        with httpx.Client(base_url=svc.url) as c:
            u = c.post(
                "/v1/uploads",
                json={"size": len(data), "filename": material.name, "sha256": hashlib.sha256(data).hexdigest()},
            ).json()
            half = len(data) // 2
            r = c.patch(
                f"/v1/uploads/{u['id']}",
                content=data[:half],
                headers={"Content-Range": f"bytes 0-{half - 1}/{len(data)}"},
            )
            assert r.json()["offset"] == half
        page.goto(svc.url + "/")
        mtime = int(material.stat().st_mtime * 1000)
        page.evaluate(
            "([k, v]) => localStorage.setItem(k, v)", [f"sbtf-file:{material.name}:{len(data)}:{mtime}", u["id"]]
        )
        page.set_input_files("#file", str(material))
        page.wait_for_selector("#upload-list tbody tr:has-text('ready')", timeout=60000)
        assert u["id"] in page.inner_text("#upload-list")
        assert "checksumming" not in page.inner_text("#upload-status")
    finally:
        page.close()
        svc.stop()
    assert not errors, errors
