"""Sim discovery: ``dns+http://NAME:PORT`` stands for every address NAME resolves to."""

from __future__ import annotations

import socket
from typing import Any

import pytest

from trainer_client.discovery import DiscoveryError, discover, expand
from trainer_client.settings import TrainerSettings


def fake_resolver(table: dict[str, list[str]]) -> Any:
    def resolve(host: str, port: int, type: int = 0) -> list[tuple[Any, ...]]:
        if host not in table:
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        family = socket.AF_INET
        return [(family, type, 6, "", (a, port)) for a in table[host] for _ in range(2)]

    return resolve


def test_plain_urls_are_kept_and_names_expand_to_every_address() -> None:
    resolve = fake_resolver({"sim": ["10.0.0.12", "10.0.0.3", "fd00::7"]})
    assert expand("http://a:8100/", resolve) == ["http://a:8100"]
    assert expand("dns+http://sim:8100", resolve) == [
        "http://10.0.0.3:8100",
        "http://10.0.0.12:8100",
        "http://[fd00::7]:8100",
    ]
    with pytest.raises(DiscoveryError, match="does not resolve"):
        expand("dns+http://nowhere:8100", resolve)
    with pytest.raises(DiscoveryError, match="expected"):
        expand("dns+ftp://sim:21", resolve)


def test_the_real_resolver_finds_loopback() -> None:
    urls = expand("dns+http://localhost:8123")
    assert "http://127.0.0.1:8123" in urls


def test_discover_waits_for_enough_replicas_then_gives_up_naming_them() -> None:
    table: dict[str, list[str]] = {"sim": ["10.0.0.1"]}
    now = [0.0]

    def sleep(seconds: float) -> None:
        now[0] += seconds
        table["sim"].append(f"10.0.0.{len(table['sim']) + 1}")  # a replica becomes ready

    urls = discover(
        ["dns+http://sim:8100", "http://other:8100"],
        min_count=4,
        wait_s=10,
        resolve=fake_resolver(table),
        clock=lambda: now[0],
        sleep=sleep,
    )
    assert len(urls) == 4 and urls[-1] == "http://other:8100"
    assert now[0] == pytest.approx(2.0)
    with pytest.raises(DiscoveryError, match=r"at least 9 .*found 4"):
        discover(
            ["dns+http://sim:8100"],
            min_count=9,
            wait_s=3,
            resolve=fake_resolver({"sim": ["10.0.0.1", "10.0.0.2", "10.0.0.3", "10.0.0.4"]}),
            clock=lambda: now[0],
            sleep=lambda s: now.__setitem__(0, now[0] + s),
        )


def test_trainer_settings_from_the_environment() -> None:
    env = TrainerSettings.from_env(
        environ={
            "CHASER_SIMS": "dns+http://sim:8100, http://b:8100",
            "CHASER_SIMS_MIN": "4",
            "CHASER_TRAIN_STEPS": "5000",
            "CHASER_TRAIN_OUT": "/runs/train",
        }
    )
    assert env.sims == ["dns+http://sim:8100", "http://b:8100"] and env.sims_min == 4
    assert env.run_fields() == {"steps": 5000, "out": env.out}
    assert str(env.out) == "/runs/train"
    assert TrainerSettings.env_names()["sims"] == "CHASER_SIMS"
