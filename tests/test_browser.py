"""End-to-end: the notebooks' widgets in a real JupyterLab, driven by headless Chromium, as a
person sees them: notebook 01 (the grid-world and delivery explorers), notebook 04 (the deep
correction explorer) and notebook 07 (the continuous-operation explorer with its queue); and
the rendered study (``docs/index.html`` and one notebook's page, figures loaded).

Opt-in (``pytest -m browser`` or ``make test-browser``); the default run deselects it. It needs
Debian's ``chromium`` (``apt-get install chromium``) and the ``playwright`` package, and skips
without them. A copy of each notebook runs in a temporary folder, with every Jupyter, IPython and
matplotlib folder under it; the screenshots go to ``build/browser/<notebook>.png``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.browser

REPO_ROOT = Path(__file__).resolve().parents[1]
SCREENSHOTS = REPO_ROOT / "build" / "browser"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
SERVER_START_S = 60  # JupyterLab answering /api/status
# Every cell run in the smoke profile: notebook 01 takes about 10 s on 2 cores; 04 and 07 train
# their smoke networks and run their sweeps (a minute or two).
RUN_ALL_S = {"01_mdp": 120, "04_correction": 600, "07_scaling": 420}
UI_MS = 30_000  # any single page action or wait

# JupyterLab user settings: every cell in the DOM (no virtual scrolling, so that the checks see
# all outputs), and no news or update checks (no network here).
LAB_SETTINGS = {
    "@jupyterlab/notebook-extension/tracker.jupyterlab-settings": {"windowingMode": "none"},
    "@jupyterlab/apputils-extension/notification.jupyterlab-settings": {
        "fetchNews": "false",
        "checkForUpdates": False,
    },
}

# True once the notebook's kernel is started, connected and idle (``window.jupyterapp`` is there
# with --LabApp.expose_app_in_browser). The toolbar's indicator alone says "idle" too early,
# before the kernel exists, and running then opens a "Select Kernel" dialog.
KERNEL_IDLE_JS = """() => {
    const panel = window.jupyterapp && window.jupyterapp.shell.currentWidget;
    const session = panel && panel.sessionContext;
    return !!session && session.isReady && !session.hasNoKernel
        && session.kernelDisplayStatus === 'idle';
}"""

# True once Run All has begun: some code cell's prompt is no longer blank ("[ ]:").
EXECUTION_STARTED_JS = """() => [...document.querySelectorAll('.jp-CodeCell .jp-InputArea-prompt')]
    .some(p => !/\\[ \\]/.test(p.textContent))"""

# True once Run All is over and the kernel idle: every code cell has an execution count, or one
# failed (Run All stops there; JupyterLab shows an error as stderr with its traceback) and no cell
# is still running ("[*]:").
RUN_ALL_DONE_JS = """() => {
    const nb = document.querySelector('.jp-NotebookPanel:not(.lm-mod-hidden) .jp-Notebook');
    if (!nb) return false;
    const prompts = [...nb.querySelectorAll('.jp-CodeCell .jp-InputArea-prompt')];
    const running = prompts.some(p => /\\[\\*\\]/.test(p.textContent));
    const all = prompts.length > 0 && prompts.every(p => /\\[\\d+\\]/.test(p.textContent));
    const failed = [...nb.querySelectorAll('.jp-OutputArea-output')].some(o =>
        o.dataset.mimeType === 'application/vnd.jupyter.error'
        || (o.dataset.mimeType === 'application/vnd.jupyter.stderr'
            && o.textContent.includes('Traceback')));
    const indicator = document.querySelector('.jp-Notebook-ExecutionIndicator');
    const idle = !indicator || indicator.getAttribute('data-status') === 'idle';
    return !running && (all || failed) && idle;
}"""

# The bytes of a widget image (a blob: or data: URL), to tell a redraw from a new URL alone.
IMAGE_BYTES_JS = """async (img) => {
    const buf = await (await fetch(img.src)).arrayBuffer();
    return Array.from(new Uint8Array(buf));
}"""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def chromium() -> str:
    path = shutil.which("chromium") or "/usr/bin/chromium"
    if not os.access(path, os.X_OK):
        pytest.skip("no chromium on this machine (Debian: apt-get install -y chromium)")
    return path


@pytest.fixture(scope="module")
def sync_playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the playwright package is not installed (pip install playwright)")
    return sync_playwright


@pytest.fixture
def lab(tmp_path, request):
    """A JupyterLab server on 127.0.0.1 serving a copy of one notebook from ``tmp_path``
    (``request.param``, a file stem; notebook 01 without one).

    The copy sits at ``tmp_path/notebooks/<name>.ipynb``, so that its default
    ``out_dir = "../build/smoke"`` lands in ``tmp_path/build/smoke``. Returns the notebook's URL.
    """
    notebook = REPO_ROOT / "notebooks" / f"{getattr(request, 'param', '01_mdp')}.ipynb"
    (tmp_path / "notebooks").mkdir()
    shutil.copyfile(notebook, tmp_path / "notebooks" / notebook.name)
    # The committed networks, as a clone has them beside notebooks/ (notebook 04 reads its 10x10
    # base networks from there); a copy, so that no run can touch the repository's files.
    shutil.copytree(REPO_ROOT / "models", tmp_path / "models")
    config = tmp_path / "config"
    env = {
        **os.environ,
        "JUPYTER_CONFIG_DIR": str(config / "jupyter"),
        "JUPYTER_DATA_DIR": str(config / "jupyter-data"),
        "JUPYTER_RUNTIME_DIR": str(config / "jupyter-runtime"),
        "IPYTHONDIR": str(config / "ipython"),
        "MPLCONFIGDIR": str(config / "matplotlib"),
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")])),
    }
    env.pop("MPLBACKEND", None)  # the kernel's inline backend, as in a person's JupyterLab
    # jupyter-lsp probes for language servers with npm, which logs into ~/.npm: not loaded here.
    (config / "jupyter").mkdir(parents=True)
    (config / "jupyter" / "jupyter_server_config.json").write_text(
        json.dumps({"ServerApp": {"jpserver_extensions": {"jupyter_lsp": False}}})
    )
    settings_dir = config / "jupyter" / "lab" / "user-settings"
    for name, settings in LAB_SETTINGS.items():
        path = settings_dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(settings))

    port, token = free_port(), secrets.token_hex(16)
    log = (tmp_path / "jupyter-lab.log").open("w")
    cmd = [
        sys.executable,
        "-m",
        "jupyter",
        "lab",
        "--no-browser",
        "--ip=127.0.0.1",
        f"--port={port}",
        "--port-retries=0",
        f"--IdentityProvider.token={token}",
        f"--notebook-dir={tmp_path}",
        f"--LabApp.user_settings_dir={settings_dir}",
        f"--LabApp.workspaces_dir={config / 'jupyter' / 'lab' / 'workspaces'}",
        "--LabApp.expose_app_in_browser=True",
        "--LabApp.news_url=None",
        "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
    ]
    if os.geteuid() == 0:
        cmd.append("--allow-root")  # containers and CI runners
    server = subprocess.Popen(
        cmd, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )
    base = f"http://127.0.0.1:{port}"

    def stop():
        # The API shuts the kernels down too; a signal to the process group is the fallback.
        if server.poll() is None:
            try:
                req = urllib.request.Request(f"{base}/api/shutdown?token={token}", method="POST")
                urllib.request.urlopen(req, timeout=5).close()
                server.wait(timeout=15)
            except (OSError, subprocess.TimeoutExpired):
                pass
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(server.pid, sig)  # the server's own session: it and its kernel
            except ProcessLookupError:
                break
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                continue
        log.close()

    request.addfinalizer(stop)

    deadline = time.monotonic() + SERVER_START_S
    while True:
        if server.poll() is not None:
            pytest.fail(f"jupyter lab exited with {server.returncode}:\n{server_log(tmp_path)}")
        try:
            urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=2).close()
            break
        except (urllib.error.URLError, OSError):
            if time.monotonic() > deadline:
                pytest.fail(f"jupyter lab not up in {SERVER_START_S} s:\n{server_log(tmp_path)}")
            time.sleep(0.5)
    return f"{base}/lab/tree/notebooks/{notebook.name}?token={token}"


def server_log(tmp_path: Path) -> str:
    return (tmp_path / "jupyter-lab.log").read_text()[-4000:]


@pytest.fixture
def page(chromium, sync_playwright, tmp_path, request):
    """A fresh headless Chromium page; Chromium's profile and caches stay under ``tmp_path``."""
    home = tmp_path / "chromium-home"
    home.mkdir()
    manager = sync_playwright().start()
    request.addfinalizer(manager.stop)
    browser = manager.chromium.launch(
        executable_path=chromium,
        args=CHROMIUM_ARGS,
        timeout=UI_MS,
        env={
            **os.environ,
            "HOME": str(home),
            "XDG_CONFIG_HOME": str(home / ".config"),
            "XDG_CACHE_HOME": str(home / ".cache"),
        },
    )
    request.addfinalizer(browser.close)
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.set_default_timeout(UI_MS)
    return page


def in_browser(name: str, check, lab, page, tmp_path):
    """Run ``check(lab, page, tmp_path)``; on failure keep a screenshot of what the page showed
    (``build/browser/<name>-failed.png``) and print the server's log. Then no uncaught page
    errors and no traceback in the server's log (the server or a kernel outside any cell)."""
    failed_shot = SCREENSHOTS / f"{name}-failed.png"
    failed_shot.unlink(missing_ok=True)  # from an earlier run
    page_errors = []
    page.on("pageerror", lambda err: page_errors.append(str(err)))
    try:
        check(lab, page, tmp_path)
    except BaseException:
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(Exception):  # a dead browser must not hide the real error
            page.screenshot(path=failed_shot, timeout=10_000)
        print(f"jupyter lab log (tail):\n{server_log(tmp_path)}")
        raise
    assert page_errors == [], f"uncaught errors in the page: {page_errors}"
    assert "Traceback" not in server_log(tmp_path), server_log(tmp_path)


def test_notebook_01_widgets_in_jupyterlab(lab, page, tmp_path):
    in_browser("01_mdp", check_notebook_01, lab, page, tmp_path)


@pytest.mark.parametrize("lab", ["04_correction"], indirect=True)
def test_notebook_04_correction_explorer_in_jupyterlab(lab, page, tmp_path):
    in_browser("04_correction", check_notebook_04, lab, page, tmp_path)


@pytest.mark.parametrize("lab", ["07_scaling"], indirect=True)
def test_notebook_07_dispatch_explorer_in_jupyterlab(lab, page, tmp_path):
    in_browser("07_scaling", check_notebook_07, lab, page, tmp_path)


def log_console_text(page) -> str:
    """Open JupyterLab's log console for the notebook and return what it shows."""
    page.evaluate("() => window.jupyterapp.commands.execute('logconsole:open')")
    console = page.locator(".jp-LogConsolePanel")
    console.wait_for()
    page.wait_for_timeout(500)  # let it render the entries logged so far
    return console.inner_text()


def run_all_cells(lab, page, tmp_path, name: str):
    """Open the notebook, Run All as a person would (Run > Run All Cells), wait for every cell,
    and check that none failed, every one ran, every widget rendered and the last cell wrote
    ``results/<name>.json``. Returns the notebook's locator."""
    page.goto(lab)
    page.locator(".jp-NotebookPanel .jp-Notebook .jp-Cell").first.wait_for()
    page.wait_for_function(KERNEL_IDLE_JS, polling=200)
    page.locator("#jp-menu-panel").get_by_role("menuitem", name="Run", exact=True).click()
    page.get_by_role("menuitem", name="Run All Cells", exact=True).click()
    page.wait_for_function(EXECUTION_STARTED_JS, polling=200)
    page.wait_for_function(RUN_ALL_DONE_JS, timeout=RUN_ALL_S[name] * 1000, polling=500)

    notebook = page.locator(".jp-NotebookPanel:not(.lm-mod-hidden) .jp-Notebook")
    assert_no_errors(notebook)
    unrun = notebook.locator(".jp-CodeCell .jp-InputArea-prompt", has_text="[ ]")
    assert unrun.count() == 0, f"{unrun.count()} code cells did not run"
    assert notebook.get_by_text("Error displaying widget").count() == 0
    results = tmp_path / "build" / "smoke" / "results" / f"{name}.json"
    assert results.is_file(), f"the last cell wrote no {results}"
    return notebook


def assert_no_errors(notebook):
    errors = notebook.locator(
        '.jp-OutputArea-output[data-mime-type="application/vnd.jupyter.error"],'
        ' .jp-RenderedText[data-mime-type="application/vnd.jupyter.error"]'
    )
    stderr = notebook.locator(
        '.jp-OutputArea-output[data-mime-type="application/vnd.jupyter.stderr"]',
        has_text="Traceback",
    )
    assert errors.count() == 0, "error output:\n" + "\n".join(errors.all_inner_texts())
    assert stderr.count() == 0, "traceback on stderr:\n" + "\n".join(stderr.all_inner_texts())


def png_digest(image) -> str:
    return hashlib.sha256(bytes(image.evaluate(IMAGE_BYTES_JS))).hexdigest()


def wait_for_redraw(page, image, before_src: str, what: str, status):
    """Wait for the widget image to get a new, decoded URL; fail with the kernel's log if not."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(
            "([img, old]) => img.src !== old && img.complete && img.naturalWidth > 0",
            arg=[image.element_handle(), before_src],
            polling=200,
        )
    except PlaywrightTimeout:
        pytest.fail(
            f"no redraw {UI_MS // 1000} s after {what} (status {status.inner_text()!r}); "
            f"the kernel's log:\n{log_console_text(page)}"
        )
    page.wait_for_function(RUN_ALL_DONE_JS, polling=500)  # the callback has finished


def finish(page, explorer, name: str, start: float):
    explorer.scroll_into_view_if_needed()
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shot = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=shot)
    # Widget callbacks run outside any cell: what they print or raise goes to the log console.
    log = log_console_text(page)
    assert "Traceback" not in log, f"a widget callback raised:\n{log}"
    print(f"screenshot: {shot} ({time.monotonic() - start:.0f} s in the browser)")


def check_notebook_01(lab, page, tmp_path):
    start = time.monotonic()
    notebook = run_all_cells(lab, page, tmp_path, "01_mdp")

    # Both explorers (grid world, delivery) rendered as live widgets, each with a decoded PNG.
    images = notebook.locator("img.widget-image")
    assert images.count() == 2, f"expected 2 explorer images, found {images.count()}"
    for i in range(2):
        assert images.nth(i).evaluate("img => img.complete && img.naturalWidth > 0")
    explorer = notebook.locator(".widget-vbox").filter(
        has=page.get_by_role("button", name="new episode")
    )
    assert explorer.count() == 1, "no delivery explorer (the box with a 'new episode' button)"
    for label in ("map", "drones", "p_act", "F_max", "seed", "step"):
        assert explorer.get_by_text(label, exact=True).count() == 1, f"no {label!r} control"
    image = explorer.locator("img.widget-image")
    seed = explorer.locator(".widget-text").filter(has_text="seed").locator("input")
    status = explorer.locator(".widget-html")
    assert seed.input_value() == "0"
    assert "exact optimal value" in status.inner_text()
    before_src, before_png = image.get_attribute("src"), png_digest(image)

    # "new episode": the next seed, a new episode, a redrawn picture.
    explorer.get_by_role("button", name="new episode").click()
    wait_for_redraw(page, image, before_src, "'new episode'", status)
    assert seed.input_value() == "1"
    assert png_digest(image) != before_png, "the image URL changed but the picture did not"
    assert "step 0/" in status.inner_text()
    assert_no_errors(notebook)
    finish(page, explorer, "01_mdp", start)


def check_notebook_07(lab, page, tmp_path):
    start = time.monotonic()
    notebook = run_all_cells(lab, page, tmp_path, "07_scaling")

    # The continuous-operation explorer: one live image, its controls, the queue in the status.
    explorer = notebook.locator(".widget-vbox").filter(has=page.locator(".widget-play"))
    assert explorer.count() == 1, "no dispatch explorer (the box with a play control)"
    for label in ("dispatch", "rate", "seed", "step"):
        assert explorer.get_by_text(label, exact=True).count() == 1, f"no {label!r} control"
    image = explorer.locator("img.widget-image")
    assert image.evaluate("img => img.complete && img.naturalWidth > 0")
    status = explorer.locator(".widget-html")
    assert "step 0/100" in status.inner_text() and "waiting" in status.inner_text()
    # The fuel-aware dispatcher first; its status counts the drones refuelling and the trips.
    assert explorer.locator("select").first.input_value() == "hungarian_fuel_aware"
    assert "refuelling" in status.inner_text() and "refuel trips" in status.inner_text()
    # The whole explorer (controls, status and every row of the map) fits the screen at once.
    explorer.scroll_into_view_if_needed()
    box, screen = explorer.bounding_box(), page.viewport_size
    assert box["height"] <= screen["height"], f"the explorer is {box['height']:.0f} px tall"
    picture = image.bounding_box()
    assert picture["y"] >= 0 and picture["y"] + picture["height"] <= screen["height"]

    # Play: the step advances on its own (jslink in the page), each step redrawn by the kernel.
    before_src, before_png = image.get_attribute("src"), png_digest(image)
    explorer.locator(".widget-play button").first.click()
    page.wait_for_function(
        "el => /step ([3-9]|[1-9][0-9])\\//.test(el.textContent)",
        arg=status.element_handle(),
        polling=200,
    )
    # The kernel sets the picture before the status: this one is of step 3 or later.
    wait_for_redraw(page, image, before_src, "play", status)
    assert png_digest(image) != before_png, "the image URL changed but the picture did not"
    explorer.locator(".widget-play button:has(.fa-pause)").click()
    page.wait_for_function(RUN_ALL_DONE_JS, polling=500)
    paused = status.inner_text()
    page.wait_for_timeout(1000)  # 300 ms a step: three more steps, were it still playing
    assert status.inner_text() == paused, "the explorer kept playing after pause"

    # Another seed: a new run from step 0 (the arrivals redrawn), a new picture.
    before_src = image.get_attribute("src")
    seed = explorer.locator(".widget-text").filter(has_text="seed").locator("input")
    seed.fill("5")
    seed.press("Enter")
    page.wait_for_function(
        "el => /step 0\\//.test(el.textContent)", arg=status.element_handle(), polling=200
    )
    wait_for_redraw(page, image, before_src, "seed 5", status)
    # Another dispatcher on the same arrivals: a new run, redrawn from step 0.
    before_src = image.get_attribute("src")
    explorer.locator("select").first.select_option("hungarian_myopic")
    wait_for_redraw(page, image, before_src, "dispatcher hungarian_myopic", status)
    assert "step 0/100" in status.inner_text()
    assert_no_errors(notebook)
    finish(page, explorer, "07_scaling", start)


def check_notebook_04(lab, page, tmp_path):
    start = time.monotonic()
    notebook = run_all_cells(lab, page, tmp_path, "04_correction")

    # The correction explorer: the decomposition and the corrected network side by side in one
    # image, each one's return and the exact optimum in the status.
    explorer = notebook.locator(".widget-vbox").filter(
        has=page.get_by_role("button", name="new episode")
    )
    assert explorer.count() == 1, "no correction explorer (the box with a 'new episode' button)"
    for label in ("seed", "step"):
        assert explorer.get_by_text(label, exact=True).count() == 1, f"no {label!r} control"
    image = explorer.locator("img.widget-image")
    assert image.evaluate("img => img.complete && img.naturalWidth > 0")
    status = explorer.locator(".widget-html")
    assert status.inner_text().count("return") >= 2 and "exact optimum" in status.inner_text()
    seed = explorer.locator(".widget-text").filter(has_text="seed").locator("input")
    first_seed, first_status = seed.input_value(), status.inner_text()
    before_src, before_png = image.get_attribute("src"), png_digest(image)

    explorer.get_by_role("button", name="new episode").click()
    wait_for_redraw(page, image, before_src, "'new episode'", status)
    assert int(seed.input_value()) == int(first_seed) + 1
    assert png_digest(image) != before_png, "the image URL changed but the picture did not"
    assert status.inner_text() != first_status, "a new episode, but the same returns and optimum"
    assert_no_errors(notebook)
    finish(page, explorer, "04_correction", start)


def test_rendered_study_pages_show_their_figures(page):
    """``docs/index.html`` as a reader opens it from a clone: every notebook listed, and one
    rendered notebook whose figures (inline PNGs) all load and whose printed results show."""
    index = REPO_ROOT / "docs" / "index.html"
    if not index.is_file():
        pytest.skip("no rendered study yet (make all writes docs/)")
    errors = []
    page.on("pageerror", lambda err: errors.append(str(err)))
    page.goto(index.as_uri())
    items = page.locator("li")
    notebooks = sorted((REPO_ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    assert items.count() == len(notebooks)
    links = page.locator("li a")
    assert links.count() >= 1, "the index links no rendered notebook"
    href = links.first.get_attribute("href")
    links.first.click()
    page.wait_for_load_state("load")
    assert page.url.endswith(href)
    figures = page.locator("img[src^='data:image/png']")
    assert figures.count() >= 1, f"{href} shows no figure"
    loaded = figures.evaluate_all("imgs => imgs.map(i => i.complete && i.naturalWidth > 0)")
    assert all(loaded), f"{loaded.count(False)} of {len(loaded)} figures of {href} did not load"
    assert page.locator(".jp-OutputArea-output pre").count() >= 1, "no printed output"
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=SCREENSHOTS / "docs-page.png")
    assert errors == [], errors
