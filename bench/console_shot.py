"""The README's picture of the console's viewer: a real service, a 48 x 48 fabric at the UBO2003
sampling compressed at preset 32, the viewer side by side at 4x zoom, written to
docs/console-viewer.png.

    .venv/bin/python bench/console_shot.py
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sparsebtf.directions import builtin  # noqa: E402
from sparsebtf.formats import write  # noqa: E402
from sparsebtf.synth import SynthSource  # noqa: E402
from tests.service_helpers import Service, upload, wait_job  # noqa: E402


def main() -> None:
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="sbtf-shot-"))
    ds = builtin("ubo2003")
    data = write(SynthSource("fabric", 48, ds, ds, seed=5), tmp / "fabric.btf").read_bytes()
    svc = Service(tmp / "data").start()
    try:
        with httpx.Client(base_url=svc.url, timeout=60) as c:
            uid = upload(c, data, chunk=1 << 22, filename="fabric.btf")["id"]
            body = {"upload_id": uid, "preset": 32, "dictionaries": 4, "samples": 8, "max_outer": 2}
            jid = c.post("/v1/jobs", json=body).json()["id"]
            assert wait_job(c, jid, timeout=900)["state"] == "succeeded"
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=shutil.which("chromium"), args=["--no-sandbox"])
            page = b.new_page(viewport={"width": 1100, "height": 900})
            page.goto(svc.url + "/")
            page.evaluate("(id) => localStorage.setItem('sbtf-uploads', JSON.stringify([id]))", uid)
            page.reload()
            page.wait_for_selector(f"#job-list tr[data-job='{jid}'][data-state=succeeded]")
            page.evaluate("(jid) => window.sbtf.openJob(jid)", jid)
            page.wait_for_function("window.sbtf.state.images.dec")
            page.select_option("#zoom", "4")
            page.fill("#exposure", "1")
            page.dispatch_event("#exposure", "input")
            page.wait_for_timeout(500)
            page.locator("#viewer").screenshot(path=str(ROOT / "docs" / "console-viewer.png"))
            b.close()
    finally:
        svc.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    print(ROOT / "docs" / "console-viewer.png")


if __name__ == "__main__":
    main()
