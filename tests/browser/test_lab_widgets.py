"""The course in a real browser: JupyterLab on a free localhost port, headless Chromium.

Every notebook of the course and every solution is opened in JupyterLab and run from the
Run menu. Whether every code cell ran without an error is read from the notebook file
JupyterLab saves (File > Save Notebook, every few seconds), not from the screen: JupyterLab
renders only the cells in view, so a long notebook's prompts never all show. Then, in
notebook 06, the style studio: a style slider and an expression slider are moved (typing
into their readouts, as a user can), and its picture must change after each and be shown
at the size it was rendered.

JupyterLab serves a copy of ``notebooks/`` in a temporary folder, with autosave
off, so the run never rewrites a tracked notebook (the test's saves go to the copy).
Each notebook's kernel is shut down after its test, so they do not pile up. The package comes from the
checkout's environment and finds its data as usual.

Needs Debian's ``chromium`` and ``chromium-driver`` (``make browser-test``
installs them with apt-get when it can), and jupyterlab and selenium (the
``lab`` and ``browser`` extras). Without them the test is skipped and says which
is missing. Nothing is downloaded: selenium is given the system chromedriver,
so its driver manager never runs.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
NOTEBOOK = "06_applications.ipynb"
COURSE = ([p.name for p in sorted((REPO / "notebooks").glob("*.ipynb"))]
          + [f"solutions/{p.name}" for p in sorted((REPO / "notebooks" / "solutions").glob("*.ipynb"))])
#: Seconds a notebook may take in the browser: the course's 5-minute limit for a solution, twice over.
RUN_TIMEOUT_S = 600
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver") or (
    "/usr/bin/chromedriver" if os.path.exists("/usr/bin/chromedriver") else None)


def _missing() -> str | None:
    try:
        import jupyterlab  # noqa: F401
        import selenium  # noqa: F401
    except ImportError as exc:
        return f"{exc.name} is not installed (pip install -e '.[lab,browser]', or make browser-test)"
    if not CHROMIUM or not CHROMEDRIVER:
        return ("Debian's chromium and chromium-driver are not installed (apt-get install chromium "
                "chromium-driver, or make browser-test as root)")
    return None


pytestmark = [pytest.mark.browser, pytest.mark.skipif(_missing() is not None, reason=_missing() or "")]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    port, token = _free_port(), "lego-browser-test"
    runtime = tmp_path_factory.mktemp("jupyter-runtime")
    root = tmp_path_factory.mktemp("lab-root") / "notebooks"
    shutil.copytree(REPO / "notebooks", root)
    settings = tmp_path_factory.mktemp("lab-settings")
    # JupyterLab reads user settings from JUPYTERLAB_SETTINGS_DIR: autosave off, so even
    # the copy is left as it was copied (a save mid-test would race the run).
    docmanager = settings / "@jupyterlab" / "docmanager-extension"
    docmanager.mkdir(parents=True)
    (docmanager / "plugin.jupyterlab-settings").write_text('{"autosave": false}')
    env = {**os.environ, "JUPYTER_RUNTIME_DIR": str(runtime), "JUPYTERLAB_SETTINGS_DIR": str(settings),
           "JUPYTERLAB_WORKSPACES_DIR": str(tmp_path_factory.mktemp("lab-workspaces")), "LEGO_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "jupyterlab", "--no-browser", f"--port={port}", "--ServerApp.ip=127.0.0.1",
         f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root}",
         "--LabApp.news_url=", "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
         *(["--allow-root"] if hasattr(os, "geteuid") and os.geteuid() == 0 else [])],
        cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 90
    while True:
        try:
            urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=2)
            break
        except OSError:
            if proc.poll() is not None or time.time() > deadline:
                proc.kill()
                pytest.fail("JupyterLab did not start within 90 s")
            time.sleep(0.5)
    yield base, token, root
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1600,1200",
                "--disable-gpu"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    yield driver
    driver.quit()


def _wait(predicate, timeout: float, what: str, step: float = 0.5):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


def _menu(driver, top: str, item: str) -> None:
    from selenium.webdriver.common.by import By

    bar = _wait(lambda: [e for e in driver.find_elements(By.CSS_SELECTOR, ".lm-MenuBar-itemLabel")
                         if e.text.strip() == top], 60, f"the {top} menu")
    bar[0].click()
    entry = _wait(lambda: [e for e in driver.find_elements(By.CSS_SELECTOR, ".lm-Menu-itemLabel")
                           if e.text.strip() == item], 10, f"the {item!r} menu entry")
    entry[0].click()


def _studio_image(driver) -> str:
    """The src of the last widget image on the page (the studio's picture)."""
    from selenium.webdriver.common.by import By

    images = driver.find_elements(By.CSS_SELECTOR, ".widget-image")
    return images[-1].get_attribute("src") if images else ""


def _set_slider(driver, label: str, value: float) -> None:
    """Type ``value`` into the readout of the last slider labelled ``label`` and press Enter."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    sliders = [s for s in driver.find_elements(By.CSS_SELECTOR, ".widget-slider")
               if s.find_elements(By.CSS_SELECTOR, ".widget-label")
               and s.find_element(By.CSS_SELECTOR, ".widget-label").text.strip() == label]
    assert sliders, f"no slider labelled {label!r} on the page"
    readout = sliders[-1].find_element(By.CSS_SELECTOR, ".widget-readout")
    driver.execute_script("arguments[0].scrollIntoView({block: 'center'});", readout)
    readout.click()
    readout.send_keys(Keys.CONTROL, "a")
    readout.send_keys(f"{value}", Keys.ENTER)


def _shut_down_kernels(base: str, token: str) -> None:
    """Delete every session of the server (its kernel with it), through JupyterLab's REST API."""
    with urllib.request.urlopen(f"{base}/api/sessions?token={token}", timeout=10) as reply:
        sessions = json.loads(reply.read())
    for session in sessions:
        request = urllib.request.Request(f"{base}/api/sessions/{session['id']}?token={token}", method="DELETE")
        urllib.request.urlopen(request, timeout=30).close()


def _run_all(browser, base: str, token: str, root: Path, name: str) -> dict:
    """Open ``name`` in JupyterLab, run all its cells, and return the saved notebook once every
    code cell has an execution count; fail at the first error output the saved file holds."""
    from selenium.webdriver.common.by import By

    # reset: a fresh workspace, so the notebooks of earlier tests are not reopened (with kernels of their own)
    browser.get(f"{base}/lab/tree/{name}?token={token}&reset")
    _wait(lambda: browser.find_elements(By.CSS_SELECTOR, ".jp-Notebook .jp-Cell"), 120, f"{name} to open")
    _wait(lambda: "Idle" in browser.find_element(By.CSS_SELECTOR, "body").text
          or browser.find_elements(By.CSS_SELECTOR, ".jp-Notebook"), 60, "the kernel")
    _menu(browser, "Run", "Run All Cells")
    path = root / name

    def saved_and_done():
        _menu(browser, "File", "Save Notebook")
        time.sleep(1)  # the save is asynchronous
        try:
            nb = json.loads(path.read_text())
        except (OSError, ValueError):
            return None  # caught mid-write: read it again next time
        code = [c for c in nb["cells"] if c["cell_type"] == "code"]
        for i, cell in enumerate(code):
            errors = [o for o in cell.get("outputs", []) if o.get("output_type") == "error"]
            if errors:
                pytest.fail(f"{name}: code cell {i + 1} of {len(code)} raised {errors[0].get('ename')}: "
                            f"{errors[0].get('evalue', '')[:300]}")
        return nb if all(isinstance(c.get("execution_count"), int) for c in code) else None

    return _wait(saved_and_done, RUN_TIMEOUT_S, f"every code cell of {name} to run", step=5)


@pytest.mark.parametrize("name", [n for n in COURSE if n != NOTEBOOK])
def test_notebook_runs_in_jupyterlab(lab, browser, name):
    base, token, root = lab
    try:
        nb = _run_all(browser, base, token, root, name)
    finally:
        _shut_down_kernels(base, token)
    counts = [c["execution_count"] for c in nb["cells"] if c["cell_type"] == "code"]
    assert counts == sorted(counts) and len(set(counts)) == len(counts), f"{name}: cells ran out of order: {counts}"


def test_studio_sliders_change_the_picture(lab, browser):
    from selenium.webdriver.common.by import By

    base, token, root = lab
    before = (REPO / "notebooks" / NOTEBOOK).read_bytes()
    try:
        _run_all(browser, base, token, root, NOTEBOOK)
        first = _wait(lambda: _studio_image(browser), 60, "the studio's picture")
        shown = browser.find_elements(By.CSS_SELECTOR, ".widget-image")[-1].size
        assert abs(shown["width"] - 256) <= 2 and abs(shown["height"] - 256) <= 2, \
            f"the studio's 256 x 256 picture is shown at {shown['width']} x {shown['height']} px"
        _set_slider(browser, "elf", 0.8)
        second = _wait(lambda: (s := _studio_image(browser)) != first and s, 60,
                       "the picture to follow the style slider")
        _set_slider(browser, "jawOpen", 0.9)  # notebook 06 runs on the ICT head: ARKit blend weights in [0, 1]
        _wait(lambda: (s := _studio_image(browser)) != second and s, 60, "the picture to follow the expression slider")
        assert not browser.find_elements(By.CSS_SELECTOR, '[data-mime-type="application/vnd.jupyter.error"]')
    finally:
        _shut_down_kernels(base, token)
    assert (REPO / "notebooks" / NOTEBOOK).read_bytes() == before, "the run changed the tracked notebook"
