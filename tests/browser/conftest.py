"""Browser tests: Debian's Chromium driven by Playwright against a real ``bcserve api`` process.

The browser may talk to the service and nothing else: every request to a non-loopback
address is aborted and recorded, and a test that caused one fails at teardown (a page that
needs the internet is a page that is blank on the machines of a lab without it).
Screenshots go to ``tests/artifacts/screenshots/`` (git-ignored) for a person to look at.
"""

from __future__ import annotations

import ipaddress
import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from tests.conftest import make_database
from tests.e2e.conftest import Service, start_service, stop_service

CHROMIUM = os.environ.get("BCSERVE_TEST_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
WAIT_MS = 30_000
"""Longest wait for an element or an action: 2 shared cores parse Swagger UI's 1.8 MB slowly."""
ADMIN_KEY = "browser-admin-key"
READ_KEY = "browser-read-key"


def is_loopback(url: str) -> bool:
    """Whether ``url`` stays on this machine (loopback host, or no network at all)."""
    parts = urlsplit(url)
    if parts.scheme in ("data", "blob", "about", "chrome-error"):
        return True
    host = (parts.hostname or "").strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@pytest.fixture(scope="session")
def start_live_service(tmp_path_factory) -> Iterator[Callable[..., Service]]:
    """Start a real ``bcserve api`` on a free port (SQLite, embedded broker), stopped at the end.

    ``start(workers=0, **env)``: ``env`` adds ``BCSERVE_*`` settings (e.g. API keys);
    ``workers`` starts that many ``bcserve worker`` processes next to it.
    """
    started: list[Service] = []

    def start(*, workers: int = 0, **env: str) -> Service:
        directory = tmp_path_factory.mktemp("browser-service")
        database_url, _ = make_database("sqlite", directory)
        service = start_service(
            directory, database_url, f"sqla+sqlite:///{directory / 'broker.db'}", workers=workers, **env
        )
        started.append(service)
        return service

    yield start
    for service in started:
        stop_service(service)


@pytest.fixture(scope="session")
def live_service(start_live_service) -> Service:
    """The API with keys on: ``ADMIN_KEY`` may write, ``READ_KEY`` may read; no worker."""
    return start_live_service(BCSERVE_API_KEYS=f"{ADMIN_KEY}:admin,{READ_KEY}:read")


@pytest.fixture(scope="session")
def browser() -> Iterator:
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: `make test` installs it (apt-get install chromium)")
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=WAIT_MS)
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield browser
        browser.close()


@pytest.fixture
def outside_requests() -> list[str]:
    """URLs the page tried to reach off this machine (each one was aborted)."""
    return []


@pytest.fixture
def page_errors() -> list[str]:
    """Uncaught JavaScript errors and console errors of the page."""
    return []


@pytest.fixture
def page(browser, outside_requests, page_errors) -> Iterator:
    """A fresh page whose network ends at loopback; fails the test if it tried to go further."""
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    context.set_default_timeout(WAIT_MS)

    def record(request) -> None:
        if not is_loopback(request.url):
            outside_requests.append(request.url)

    def route(route) -> None:
        if is_loopback(route.request.url):
            route.continue_()
        else:
            route.abort("internetdisconnected")

    context.on("request", record)
    context.route("**/*", route)
    page = context.new_page()
    page.on("pageerror", lambda exc: page_errors.append(str(exc)))
    page.on("console", lambda m: page_errors.append(m.text) if m.type == "error" else None)
    yield page
    context.close()
    assert outside_requests == [], f"the page tried to leave the machine: {outside_requests}"


@pytest.fixture(scope="session")
def screenshots_dir() -> Path:
    directory = ARTIFACTS / "screenshots"
    directory.mkdir(parents=True, exist_ok=True)
    return directory


@pytest.fixture
def screenshot(page, screenshots_dir, request) -> Callable[[str], Path]:
    """``screenshot("name")`` saves the page as ``<test>-<name>.png`` and returns its path.

    ``full_page=False`` keeps only the viewport (what a person sees after scrolling there).
    """

    def take(name: str, *, full_page: bool = True) -> Path:
        stem = re.sub(r"[^\w.-]+", "-", f"{request.node.name}-{name}").strip("-")
        path = screenshots_dir / f"{stem}.png"
        page.screenshot(path=str(path), full_page=full_page)
        return path

    return take
