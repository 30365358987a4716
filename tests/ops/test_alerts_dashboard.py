"""The Prometheus alert rules and the Grafana dashboard under ops/: promtool checks and unit-tests
the rules, and every metric name they use is one a real ``den3d serve`` exports at /metrics."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from tests.faults.processes import ApiProcess, multipart, serving, synthetic_triplet
from tests.service.conftest import READ, TEACH
from tests.support.db import sqlite_url

OPS = Path(__file__).resolve().parents[2] / "ops"
RULES = OPS / "prometheus" / "den3d-rules.yml"
RULE_TESTS = OPS / "prometheus" / "den3d-rules.test.yml"
DASHBOARD = OPS / "grafana" / "den3d-dashboard.json"

#: Set to 1 (CI installs Debian's prometheus package) to fail instead of skipping without it.
REQUIRE_PROMTOOL_ENV = "DEN3D_TEST_REQUIRE_PROMTOOL"

#: The alerts ops must act on; each has a case in den3d-rules.test.yml.
REQUIRED_ALERTS = {
    "Den3dNoLearningWorker",
    "Den3dQueuedJobsAgeing",
    "Den3dLearningJobsFailing",
    "Den3dVersionAwaitsReview",
    "Den3dRecognizeErrors",
    "Den3dLoadShedding",
    "Den3dRecognizeLatencyP99High",
    "Den3dUnknownRateJump",
}

#: What PromQL says besides metric names (functions, aggregations, operators).
PROMQL_WORDS = {
    "sum", "max", "min", "avg", "count", "rate", "irate", "increase", "delta", "vector",
    "histogram_quantile", "offset", "and", "or", "unless", "absent", "bool",
}  # fmt: skip
#: Prometheus' own series about a scrape: not exported by den3d, written by the scraper.
SCRAPE_SERIES = {"up"}


def _promtool() -> str:
    found = shutil.which("promtool")
    if found is None:
        reason = "promtool missing (Debian: apt-get install prometheus)"
        if os.environ.get(REQUIRE_PROMTOOL_ENV, "").strip().lower() in ("1", "true", "yes"):
            pytest.fail(f"{reason}; {REQUIRE_PROMTOOL_ENV}=1 makes that a failure")
        pytest.skip(reason)
    return found


def _rules() -> list[dict[str, Any]]:
    doc = yaml.safe_load(RULES.read_text())
    return [rule for group in doc["groups"] for rule in group["rules"]]


def _dashboard_exprs() -> list[str]:
    dash = json.loads(DASHBOARD.read_text())
    return [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]


def metric_names(expr: str) -> set[str]:
    """The metric names a PromQL expression reads."""
    bare = re.sub(r'"(?:[^"\\]|\\.)*"', "", expr)  # strings (label values)
    bare = re.sub(r"\{[^}]*\}", "", bare)  # label matchers
    bare = re.sub(r"\[[^\]]*\]", "", bare)  # ranges
    bare = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", "", bare)
    tokens = set(re.findall(r"\b[a-zA-Z_:][a-zA-Z0-9_:]*\b", bare))
    return tokens - PROMQL_WORDS


def test_metric_names_are_read_from_promql() -> None:
    expr = (
        'histogram_quantile(0.99, sum by (le) (rate(den3d_http_request_seconds_bucket{route=~"/v1/'
        'recognize.*",le="+Inf"}[5m]))) > 0.5 and max(x_total offset 30m) or vector(0)'
    )
    assert metric_names(expr) == {"den3d_http_request_seconds_bucket", "x_total"}


def test_the_rules_pass_promtool_check_and_their_unit_tests() -> None:
    promtool = _promtool()
    checked = subprocess.run(
        [promtool, "check", "rules", str(RULES)], capture_output=True, text=True, timeout=60
    )
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert f"SUCCESS: {len(_rules())} rules found" in checked.stdout
    tested = subprocess.run(
        [promtool, "test", "rules", RULE_TESTS.name],
        cwd=RULE_TESTS.parent,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert tested.returncode == 0, tested.stdout + tested.stderr
    assert "SUCCESS" in tested.stdout


def test_every_alert_ops_must_act_on_exists_and_is_unit_tested() -> None:
    alerts = {rule["alert"] for rule in _rules()}
    assert alerts >= REQUIRED_ALERTS
    cases = yaml.safe_load(RULE_TESTS.read_text())["tests"]
    tested = {
        check["alertname"]
        for case in cases
        for check in case["alert_rule_test"]
        if check["exp_alerts"]
    }
    assert tested == alerts, f"alerts never seen firing in a test: {alerts - tested}"
    for rule in _rules():
        assert rule["labels"]["severity"] in ("critical", "warning", "info")
        assert rule["annotations"]["summary"]


def test_the_dashboard_is_grafana_json_with_a_query_in_every_panel() -> None:
    dash = json.loads(DASHBOARD.read_text())
    assert dash["title"] == "den3d" and dash["uid"]
    panels = [p for p in dash["panels"] if p["type"] != "row"]
    assert len(panels) >= 12
    assert len({p["id"] for p in dash["panels"]}) == len(dash["panels"])
    for panel in panels:
        assert panel["targets"], panel["title"]
        assert all(t["expr"].strip() and t["refId"] for t in panel["targets"]), panel["title"]


def _exported_names(text: str) -> set[str]:
    names: set[str] = set()
    for family in text_string_to_metric_families(text):
        names.add(family.name)
        names.update(sample.name for sample in family.samples)
        if family.type == "counter":
            names.add(f"{family.name}_total")
        if family.type == "histogram":
            names.update(f"{family.name}_{s}" for s in ("bucket", "sum", "count"))
    return names


def test_every_metric_the_rules_and_dashboard_read_is_exported_by_a_real_server(
    tmp_path: Path,
) -> None:
    """``den3d serve`` with its supervised worker: teach two categories, learn, recognize."""
    api = ApiProcess(
        "api",
        database_url=sqlite_url(tmp_path),
        log_dir=tmp_path,
        env={"DEN3D_START_WORKER": "true", "DEN3D_LEARNING_REFRESH_S": "0.5"},
    )
    with serving(api), api.client() as client:
        for category in (0, 1):
            r = client.post(
                "/v1/teach",
                data={"label": f"cat{category}"},
                files=multipart(synthetic_triplet(category)),
                headers=TEACH,
            )
            assert r.status_code == 202, r.text
        deadline = time.monotonic() + 180
        while True:  # 409 until the first version is learned and this replica serves it
            r = client.post("/v1/recognize", files=multipart(synthetic_triplet(0, 3)), headers=READ)
            if r.status_code != 409:
                break
            assert time.monotonic() < deadline, api.tail()
            time.sleep(0.5)
        assert r.status_code == 200, r.text
        time.sleep(1.0)  # one learning-monitor refresh after the learned version
        text = httpx.get(f"{api.url}/metrics", headers=READ, timeout=30).text
    exported = _exported_names(text)
    used: dict[str, set[str]] = {}
    for rule in _rules():
        for name in metric_names(rule["expr"]):
            used.setdefault(name, set()).add(f"rule {rule['alert']}")
    for expr in _dashboard_exprs():
        for name in metric_names(expr):
            used.setdefault(name, set()).add("dashboard")
    assert len(used) >= 15
    missing = {name: where for name, where in used.items() if name not in exported | SCRAPE_SERIES}
    assert not missing, f"metric names den3d does not export: {missing}"
