"""Shared test setup: ROS logs under the project, one ROS_DOMAIN_ID per test, tiny layouts."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_ROS_HOME = REPO / ".ros_home"
_ROS_HOME.mkdir(exist_ok=True)
# never write into the user's ~/.ros during tests
os.environ["ROS_HOME"] = str(_ROS_HOME)
os.environ["ROS_LOG_DIR"] = str(_ROS_HOME / "log")
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# distinct domain ids per test; under pytest-xdist (`make test` runs 2 workers) each worker cycles through
# its own disjoint block of ids in 10..209, so two tests running at once never share a DDS domain.
# 0-9 are left to the user's own graph (Fast DDS allows ids up to 232). BIVIEW_TEST_DOMAINS=FIRST:COUNT narrows
# the range, so two pytest runs on one machine (two checkouts, two sessions) can be given disjoint ids.
_worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").lstrip("gw") or "0")
_workers = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
_first, _, _count = os.environ.get("BIVIEW_TEST_DOMAINS", "10:200").partition(":")
_DOMAIN_FIRST, _DOMAIN_COUNT = int(_first), int(_count or 200)
if not (0 <= _DOMAIN_FIRST and _DOMAIN_FIRST + _DOMAIN_COUNT <= 233):
    raise RuntimeError(f"conftest: BIVIEW_TEST_DOMAINS={_first}:{_count} is outside the ROS_DOMAIN_ID range 0..232")
_DOMAIN_BLOCK = _DOMAIN_COUNT // _workers
if _worker >= _workers or _DOMAIN_BLOCK < 1:
    raise RuntimeError(f"conftest: xdist worker {_worker} of {_workers}: no ROS_DOMAIN_ID block left "
                       "(at most 200 workers)")
_domain_ids = itertools.count()


@pytest.fixture
def ros_domain_id(monkeypatch: pytest.MonkeyPatch) -> int:
    """A ROS_DOMAIN_ID of this test's own, set in the environment (child processes inherit it)."""
    dom = _DOMAIN_FIRST + _worker * _DOMAIN_BLOCK + next(_domain_ids) % _DOMAIN_BLOCK
    monkeypatch.setenv("ROS_DOMAIN_ID", str(dom))
    return dom


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The source tree root."""
    return REPO


@pytest.fixture(scope="session")
def layout():
    """The shipped hand layout (HandLayout.default())."""
    from biview_touch_ros.core.layout import HandLayout

    return HandLayout.default()


@pytest.fixture(scope="session")
def tiny():
    """The unit-test model config (config/model_tiny.yaml)."""
    from biview_touch_ros.model import ModelConfig

    return ModelConfig.load("tiny")
