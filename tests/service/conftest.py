"""Shared fixtures of the service tests: one way to build the app and its TestClient.

``client`` is a module-wide TestClient of ``create_app(service_settings)``; a test module
with other limits overrides ``service_settings`` (a module-scoped fixture). ``make_client``
builds a client for one test (its own settings or an app the test changed), closed after it.
Server exceptions become 500 responses (``raise_server_exceptions=False``), as a real
server sends them, so that "never a 500" is what the tests check.
"""
from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """One small request per method through an app without a job time limit, once per test process.

    On a cold numba cache (a fresh clone) the first strain job compiles the kernels, which
    takes longer than the short ``max_job_s`` some modules set: without this, whichever
    service module runs first in a process (under pytest-xdist, any of them) would see its
    job time out or find the single job slot still taken by the compiling job.
    """
    from service_harness import warm_up_files

    with _client(create_app(Settings(max_jobs=1, max_job_s=3600.0))) as c:
        for method in ("fem", "fd", "lsq"):
            r = c.post("/v1/strain", files=warm_up_files(), data={"method": method})
            assert r.status_code == 200, r.text


def _client(app) -> TestClient:
    return TestClient(app, raise_server_exceptions=False)


@pytest.fixture(scope="module")
def service_settings() -> Settings:
    return Settings(max_jobs=2)


@pytest.fixture(scope="module")
def client(service_settings):
    with _client(create_app(service_settings)) as c:
        yield c


@pytest.fixture
def make_client():
    """``make_client(settings_or_app=None) -> TestClient`` (started; closed at the end of the test)."""
    opened = []

    def make(settings_or_app=None) -> TestClient:
        app = settings_or_app if hasattr(settings_or_app, "router") else create_app(settings_or_app or Settings())
        c = _client(app).__enter__()
        opened.append(c)
        return c

    yield make
    for c in reversed(opened):
        c.__exit__(None, None, None)
