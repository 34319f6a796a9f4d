"""The hub's web pages on a seeded hub, over plain HTTP and in a real headless browser.

Plain HTTP checks of every page, and the same pages in a real headless Chromium (Debian's
``chromium`` + ``chromium-driver``, driven by selenium) with screenshots.
``MODHUB_SCREENSHOTS=DIR`` keeps the screenshots there (docs/screenshots/ holds the
committed ones); CI installs the browser with ``.ci/with-chromium.sh``.
"""

from __future__ import annotations

import os
import shutil
import urllib.parse
import urllib.request
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from composefixtures import diffusion_source, guidance_source, hopper_random
from serverfixtures import served

from modhub.artifacts import Manifest
from modhub.artifacts.codecs import dataset_to_artifact
from modhub.hub import Hub
from modhub.server.api import ServeConfig

CURVE = {"windows": 3, "points": [
    {"step": s, "bc_loss": 1.0 / s, "q_loss": -0.5 / s, "critic_loss": 0.3 / s, "q": 20.0 + s / 10,
     "td_target": 20.5 + s / 10, "mem/peak_rss_mb": 557.0, "time/step_ms": 9.0 - s / 100} for s in (100, 200, 300)]}
EVALS = {"points": [{"step": s, "eval/return": 50.0 + s / 10, "eval/score": 3.0 + s / 100,
                     "eval/score_ci95_low": 2.0 + s / 100, "eval/score_ci95_high": 4.0 + s / 100}
                    for s in (100, 200, 300)]}


def seed_hub(home: Path) -> Hub:
    """A seeded hub on which every page has something real to show.

    Dataset -> guidance -> (frozen) diffusion -> policy, a far guidance (FAIL), stored reports,
    one evaluation and a learning curve.
    """
    h = Hub(home=home)
    data = hopper_random(300)
    d = h.push("dataset", "hopper-random", dataset_to_artifact(data))
    g = h.push("guidance", "hopper-iql", guidance_source(data), lineage=[("trained_on", d)], alias="best")
    t, m = diffusion_source(data)
    m = Manifest.model_validate({**m.model_dump(mode="json"), "training": {"mode": "gfdt"},
                                 "details": {**m.details, "curve": CURVE, "evals": EVALS}})
    dv = h.push("diffusion", "hopper-dql-gfdt", (t, m), lineage=[("trained_on", d), ("guided_by", g, {"frozen": True})])
    far_data = replace(data, observations=data.observations + np.float32(6.0),
                       next_observations=data.next_observations + np.float32(6.0))  # another state distribution
    h.push("guidance", "far-iql", guidance_source(far_data, seed=3))
    t, m = diffusion_source(data, seed=1)
    joint = h.push("diffusion", "hopper-dql-joint", (t, m.model_copy(update={"training": {"mode": "joint"}})),
                   lineage=[("trained_on", d)])
    h.push("guidance", "hopper-dql-joint-critic", guidance_source(data, seed=2),
           lineage=[("trained_on", d), ("init_from", joint)])
    h.compat_matrix()
    p = h.compose(g.ref, dv.ref)
    h.evaluate(p.ref, episodes=2, num_envs=2, seed=0)
    h.evaluate((g.ref, joint.ref), episodes=2, num_envs=2, seed=0)  # a second group: the joint baseline
    return h


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str, Hub]]:
    pytest.importorskip("gymnasium")
    h = seed_hub(tmp_path_factory.mktemp("web-hub"))
    _, token = h.token_create("viewer", "read")
    with served(h, ServeConfig()) as url:
        yield url, token, h
    h.close()


def get(url: str, path: str, token: str | None = None) -> tuple[int, str]:
    req = urllib.request.Request(url + path, headers={"cookie": f"modhub_token={token}"} if token else {})

    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *args: object, **kwargs: object) -> None:
            return None

    opener = urllib.request.build_opener(NoRedirect)
    try:
        with opener.open(req, timeout=60) as resp:
            return resp.status, resp.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def test_pages_need_a_login_and_show_the_hub(site: tuple[str, str, Hub]) -> None:
    url, token, _ = site
    status, _ = get(url, "/")
    assert status == 303  # to /login
    status, body = get(url, "/", token)
    assert status == 200 and "diffusion/hopper-dql-gfdt:v1" in body and "policy/" in body
    status, body = get(url, "/?kind=guidance", token)
    assert "guidance/far-iql:v1" in body and "diffusion/hopper-dql-gfdt" not in body
    status, body = get(url, "/v?ref=" + urllib.parse.quote("guidance/hopper-iql@best"), token)
    assert status == 200 and "/api/v1/blob?ref=guidance%2Fhopper-iql%3Av1%40sha256%3A" in body
    assert "alias history" in body and "<td>best</td>" in body
    status, body = get(url, "/v?ref=" + urllib.parse.quote("diffusion/hopper-dql-gfdt"), token)
    assert "BC and Q losses" in body and "training speed" in body and "evaluation score" in body  # panels
    # the model card: recipe and mode, the curve's last evaluation, and the stored evaluations it is part of
    assert "<tr><th>recipe</th><td>dql gfdt</td></tr>" in body
    assert "<tr><th>last curve point</th><td>6.0 D4RL-normalised at step 300</td></tr>" in body
    evals = body.split("<table id=version-evals>", 1)[1].split("</table>", 1)[0]
    assert evals.count("<tr><td>") == 1 and "<td>policy/hopper-dql-gfdt-with-hopper-iql:v1</td>" in evals
    status, body = get(url, "/v?ref=" + urllib.parse.quote("guidance/hopper-iql"), token)
    evals = body.split("<table id=version-evals>", 1)[1].split("</table>", 1)[0]
    assert evals.count("<tr><td>") == 2 and "guidance/hopper-iql:v1 + diffusion/hopper-dql-joint:v1" in evals
    status, body = get(url, "/v?ref=" + urllib.parse.quote("guidance/far-iql"), token)
    assert "<h2>evaluations</h2><p class=muted>none stored" in body
    status, body = get(url, "/v?ref=" + urllib.parse.quote("dataset/hopper-random"), token)
    assert "<tr><th>transitions</th><td>300" in body and "version-evals" not in body
    status, body = get(url, "/lineage?ref=" + urllib.parse.quote("diffusion/hopper-dql-gfdt"), token)
    assert 'class="edge frozen" data-parent="guidance/hopper-iql:v1" data-child="diffusion/hopper-dql-gfdt:v1"' \
        in body
    assert 'data-parent="dataset/hopper-random:v1" data-child="diffusion/hopper-dql-gfdt:v1"' in body
    status, body = get(url, "/compat", token)
    assert "cell PASS" in body and "cell FAIL" in body and "frechet" in body.lower()
    status, body = get(url, "/evals", token)
    assert "policy/hopper-dql-gfdt-with-hopper-iql:v1" in body and "hopper-random / gfdt" in body
    status, body = get(url, "/v?ref=" + urllib.parse.quote("../etc/passwd"), token)
    assert status == 400 and "InvalidRef" in body


def _browser() -> object:
    webdriver = pytest.importorskip("selenium.webdriver")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_bin = shutil.which("chromedriver")
    if not chromium or not driver_bin:
        if os.environ.get("CI") == "true":
            pytest.fail("CI must have Debian's chromium and chromium-driver (.ci/with-chromium.sh installs them)")
        pytest.skip("no chromium / chromedriver (apt-get install chromium chromium-driver)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1000"):
        opts.add_argument(arg)
    return webdriver.Chrome(options=opts, service=webdriver.ChromeService(executable_path=driver_bin))


def test_every_page_in_headless_chromium(site: tuple[str, str, Hub], tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    url, token, _ = site
    shots = Path(os.environ.get("MODHUB_SCREENSHOTS") or tmp_path)
    shots.mkdir(parents=True, exist_ok=True)
    driver = _browser()
    try:
        driver.get(url + "/")  # type: ignore[attr-defined]
        assert driver.current_url.endswith("/login")  # type: ignore[attr-defined]
        driver.find_element(By.NAME, "token").send_keys(token)  # type: ignore[attr-defined]
        driver.find_element(By.CSS_SELECTOR, "button[type=submit]").click()  # type: ignore[attr-defined]
        WebDriverWait(driver, 30).until(lambda d: d.find_elements(By.ID, "artifacts"))
        refs = [a.text for a in driver.find_elements(By.CSS_SELECTOR, "#artifacts td:first-child a")]  # type: ignore[attr-defined]
        assert "guidance/hopper-iql:v1" in refs and "diffusion/hopper-dql-gfdt:v1" in refs
        driver.save_screenshot(str(shots / "artifacts.png"))  # type: ignore[attr-defined]

        driver.get(url + "/lineage?ref=" + urllib.parse.quote("diffusion/hopper-dql-gfdt:v1"))  # type: ignore[attr-defined]
        frozen = driver.find_elements(By.CSS_SELECTOR, "#lineage-graph g.edge.frozen")  # type: ignore[attr-defined]
        assert [f.get_attribute("data-parent") for f in frozen] == ["guidance/hopper-iql:v1"]
        nodes = {n.get_attribute("data-ref") for n in driver.find_elements(By.CSS_SELECTOR, "#lineage-graph g.node")}  # type: ignore[attr-defined]
        assert {"dataset/hopper-random:v1", "guidance/hopper-iql:v1", "diffusion/hopper-dql-gfdt:v1"} <= nodes
        driver.save_screenshot(str(shots / "lineage.png"))  # type: ignore[attr-defined]
        driver.get(url + "/lineage")  # type: ignore[attr-defined]  # the whole hub
        edges = driver.find_elements(By.CSS_SELECTOR, "#lineage-graph g.edge")  # type: ignore[attr-defined]
        assert ("diffusion/hopper-dql-joint:v1", "guidance/hopper-dql-joint-critic:v1") in {
            (x.get_attribute("data-parent"), x.get_attribute("data-child")) for x in edges}
        driver.save_screenshot(str(shots / "lineage-hub.png"))  # type: ignore[attr-defined]

        driver.get(url + "/compat")  # type: ignore[attr-defined]
        cells = driver.find_elements(By.CSS_SELECTOR, "#matrix td.cell")  # type: ignore[attr-defined]
        verdicts = {c.text for c in cells}
        assert {"PASS", "FAIL"} <= verdicts
        fail = next(c for c in cells if c.text == "FAIL")
        assert "frechet" in (fail.get_attribute("title") or "").lower()  # the distances on hover
        assert fail.value_of_css_property("background-color") in ("rgba(198, 40, 40, 1)", "rgb(198, 40, 40)")
        driver.save_screenshot(str(shots / "matrix.png"))  # type: ignore[attr-defined]
        fail.find_element(By.TAG_NAME, "a").click()
        WebDriverWait(driver, 30).until(lambda d: d.find_elements(By.ID, "checks"))
        assert driver.find_element(By.TAG_NAME, "h1").text == "compatibility report"  # type: ignore[attr-defined]
        assert "FAIL" in driver.find_element(By.ID, "checks").text  # type: ignore[attr-defined]

        driver.get(url + "/evals")  # type: ignore[attr-defined]
        header = driver.find_elements(By.CSS_SELECTOR, "#evals th")[3]  # type: ignore[attr-defined]
        header.click()  # sorts without a round trip
        assert "policy/hopper-dql-gfdt-with-hopper-iql:v1" in driver.find_element(By.ID, "evals").text  # type: ignore[attr-defined]
        driver.save_screenshot(str(shots / "evals.png"))  # type: ignore[attr-defined]

        driver.get(url + "/v?ref=" + urllib.parse.quote("diffusion/hopper-dql-gfdt:v1"))  # type: ignore[attr-defined]
        assert driver.find_element(By.ID, "download").get_attribute("href")  # type: ignore[attr-defined]
        assert "BC and Q losses" in driver.page_source  # type: ignore[attr-defined]
        driver.save_screenshot(str(shots / "version.png"))  # type: ignore[attr-defined]
    finally:
        driver.quit()  # type: ignore[attr-defined]
    for name in ("artifacts", "lineage", "lineage-hub", "matrix", "evals", "version"):
        assert (shots / f"{name}.png").read_bytes()[:4] == b"\x89PNG"


def test_the_model_card_reads_a_foreign_manifest_without_failing() -> None:
    """``details`` is free-form: malformed entries leave their rows out, the page still renders."""
    from modhub.server.web import card_rows

    data = hopper_random(50)
    _, m = diffusion_source(data)
    good = Manifest.model_validate({**m.model_dump(mode="json"), "training": {"mode": "joint", "loop": {"steps": 1000}},
                                    "details": {**m.details, "evals": {"episodes": 10, "points": [
                                        {"step": 1000, "eval/score": 41.25}]},
                                                "members": {"run": "a1", "seed": 0, "stacked": True,
                                                            "seeds": [0, 1, 2]}}})
    rows = dict(card_rows(good))
    assert rows["recipe"] == "dql joint" and rows["training steps"] == "1,000"
    assert rows["seed"] == f"{m.seed} (one member of a stacked run of seeds 0, 1, 2)"
    assert rows["last curve point"] == "41.2 D4RL-normalised at step 1,000 (10 episodes)"
    late = {"points": [{"step": "late", "eval/score": 1.0}]}
    bad = Manifest.model_validate({**m.model_dump(mode="json"), "training": {"loop": "fast"},
                                   "details": {**m.details, "evals": late}})
    rows = dict(card_rows(bad))
    assert "training steps" not in rows and "last curve point" not in rows and rows["seed"] == str(m.seed)
    ds = Manifest.model_validate({**dataset_to_artifact(data)[1].model_dump(mode="json"), "details": {"dataset": "x"}})
    assert "transitions" not in dict(card_rows(ds))
