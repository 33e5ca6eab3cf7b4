"""Load a page from disk in headless Chromium as a person would see it: the DOM after load (our
report marks how many images decoded and how many resources it fetched), a screenshot, and
Chromium's network log, from which every request the page itself made is listed."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars"]


def chromium() -> str:
    """Path of Chromium; skipped when absent, unless QFTJAX_REQUIRE_BROWSER=1 (CI installs it)."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("QFTJAX_REQUIRE_BROWSER") == "1":
        pytest.fail("Chromium is required (QFTJAX_REQUIRE_BROWSER=1) but not installed")
    pytest.skip("Chromium not installed (Debian: apt-get install chromium; .ci/run installs it)")


def _page_requests(netlog: Path) -> list[str]:
    """URLs the page requested: URL requests with a page initiator (the browser's own service
    requests carry 'not an origin'), excluding file: and data: URLs."""
    data = json.loads(netlog.read_text())
    urls = []
    for e in data.get("events", []):
        p = e.get("params") or {}
        url, initiator = p.get("url"), p.get("initiator")
        if url and initiator is not None and initiator != "not an origin" and not url.startswith(("data:", "file:")):
            urls.append(url)
    return sorted(set(urls))


def load(page: Path, width: int = 1200, height: int = 2400) -> dict:
    """{"dom": str, "body": {attr: value}, "screenshot": Path, "requests": [url]} of ``page``."""
    exe = chromium()
    page = Path(page).resolve()
    work = Path(tempfile.mkdtemp(prefix="qftjax-browser-"))
    common = FLAGS + [f"--user-data-dir={work / 'profile'}", f"--window-size={width},{height}"]
    netlog = work / "net.json"
    dom = subprocess.run([exe, *common, f"--log-net-log={netlog}", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=120).stdout
    shot = work / "screenshot.png"
    subprocess.run([exe, *common, f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=120)
    m = re.search(r"<body([^>]*)>", dom)
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', m.group(1))) if m else {}
    return {"dom": dom, "body": attrs, "screenshot": shot, "requests": _page_requests(netlog) if netlog.exists() else None}
