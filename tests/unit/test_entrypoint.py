"""`shared.entrypoint.run_service`: what ``python -m services.<name>`` does before uvicorn runs."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic_settings import SettingsConfigDict
from starlette.types import ASGIApp

from shared import entrypoint
from shared.settings import ServiceSettings


class _Settings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="LEAFGRASP_ENTRYTEST_")


def _app(settings: _Settings) -> ASGIApp:
    async def app(scope: Any, receive: Any, send: Any) -> None:
        raise AssertionError("not served in this test")

    return app


def test_invalid_settings_exit_2_with_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("LEAFGRASP_ENTRYTEST_HTTP_PORT", "not-a-port")
    served: list[object] = []
    monkeypatch.setattr(entrypoint, "serve", lambda *a, **k: served.append(a))

    assert entrypoint.run_service("entrytest", _Settings, _app) == entrypoint.EXIT_INVALID_SETTINGS

    assert capsys.readouterr().err.startswith("entrytest: invalid settings: ")
    assert served == []


@pytest.mark.parametrize("budget_first", [False, True])
def test_serves_on_the_configured_address(monkeypatch: pytest.MonkeyPatch, budget_first: bool) -> None:
    monkeypatch.setenv("LEAFGRASP_ENTRYTEST_HTTP_PORT", "8199")
    monkeypatch.setenv("LEAFGRASP_ENTRYTEST_THREADS", "2")
    served: list[tuple[Any, ...]] = []
    budgets: list[int] = []
    monkeypatch.setattr(entrypoint, "serve", lambda app, host, port, **kw: served.append((host, port, kw)))
    monkeypatch.setattr(entrypoint, "apply_thread_budget", budgets.append)
    monkeypatch.setattr(entrypoint, "configure_logging", lambda *a, **k: None)

    assert entrypoint.run_service("entrytest", _Settings, _app, thread_budget_before_app=budget_first) == 0

    assert served == [("127.0.0.1", 8199, {"log_level": "INFO"})]
    assert budgets == ([2] if budget_first else [])
