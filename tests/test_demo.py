"""The demo: the Player's frame logic, the model's evaluation rate, and the web viewer in headless Chromium.

The browser test starts `python -m experiments.run demo` on a free port, opens it in Debian's chromium
(--headless --no-sandbox --disable-gpu, WebGL through SwiftShader), talks to it over the Chrome DevTools
protocol with a small websocket client (the `websockets` package viser already brings), waits for the
3D canvas, checks a screenshot is not blank, pauses the motion, moves the first shape slider with the
keyboard and checks that the mesh the server sends changes (the checksum the GUI shows, and the picture).
"""
from __future__ import annotations

import base64
import io
import itertools
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_export import ROOT, cached_model, write_clip, write_run

import jsoft
from jsoft.bench.demo import benchmark
from jsoft.body.toy import toy_body
from jsoft.viz import viewer

CHROMIUM_INSTALL = "apt-get update && apt-get install -y chromium"  # chromium-driver is not needed
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--window-size=900,650")


@pytest.fixture(scope="module")
def toy_setup(tmp_path_factory):
    body = toy_body()
    params, _ = cached_model("toy")
    folder = tmp_path_factory.mktemp("clips")
    write_clip(folder / "sway.npz", body, frames=120, seed=1)
    write_clip(folder / "walk.npz", body, frames=60, fps=30.0, seed=2)
    return body, params, folder


def test_player_matches_apply_and_loops(toy_setup):
    body, params, folder = toy_setup
    clip = viewer.load_clip(folder / "sway.npz", body)
    assert clip.num_frames == 120 and clip.name == "sway"
    beta = np.array([0.5, -0.5, 0.0, 0.0], np.float32)
    player = viewer.Player(params, body, [clip], beta)
    player.set_playing(False)
    frames = [player.vertices]
    for _ in range(9):
        player.advance()
        frames.append(player.vertices)
    # The player's frames == jsoft.stream_step from its initial carry over the same frames, then skinning.
    stream = jax.jit(jsoft.stream_step)
    carry, offsets = jsoft.stream_init(params), []
    for t in range(10):
        carry, off = stream(params, carry, jnp.asarray(clip.theta[t]), jnp.asarray(clip.trans[t]), jnp.asarray(beta))
        offsets.append(off)
    offsets = jnp.stack(offsets)
    skin = jax.jit(lambda *a: jsoft.body.skin(body, *a))
    ref = skin(jnp.asarray(beta), jnp.asarray(clip.theta[:10]), jnp.asarray(clip.trans[:10]), offsets)
    np.testing.assert_allclose(np.stack(frames), np.asarray(ref), atol=2e-5)
    # Soft tissue off: plain skinning, and the magnitude is zero.
    player.set_soft(False)
    plain = skin(jnp.asarray(beta), jnp.asarray(clip.theta[9:10]), jnp.asarray(clip.trans[9:10]),
                 jnp.zeros((1, body.num_vertices, 3)))[0]
    np.testing.assert_allclose(player.vertices, np.asarray(plain), atol=1e-6)
    assert np.all(player.magnitude == 0)
    # While paused, a new beta re-evaluates the current frame; the end of the clip loops to frame 0.
    before = player.vertices.copy()
    player.set_beta(0, 2.0)
    assert not np.allclose(before, player.vertices)
    for _ in range(clip.num_frames - 9):
        player.advance()
    assert player.t == 0


def test_player_tick_follows_real_time(toy_setup):
    body, params, folder = toy_setup
    player = viewer.Player(params, body, [viewer.load_clip(folder / "sway.npz", body)])
    assert not player.tick(100.0)  # the first tick starts the clock
    assert player.tick(100.0 + 5.5 / 60) and player.t == 5
    assert player.tick(100.0 + 60.0) and player.t == 13  # far behind: at most 8 frames, then drop time
    player.set_playing(False)
    assert not player.tick(200.0)


def test_band_meshes_partition_faces():
    body = toy_body()
    verts, faces = np.asarray(body.template), np.asarray(body.faces)
    mag = verts[:, 1]  # 0..1 m: every band gets faces
    bands = viewer.band_meshes(verts, faces, mag, 1.0)
    assert len(bands) == viewer.BANDS
    assert sum(len(f) for _, f, _ in bands) == len(faces)
    tris = {tuple(sorted(map(tuple, np.round(v[f], 6).reshape(-1, 3).tolist()))) for v, fs, _ in bands for f in fs}
    assert len(tris) == len(faces)  # each face exactly once, with its own vertices


def test_model_evaluation_sustains_60_fps_on_the_default_body():
    """One avatar of the default body (3,436 vertices) with a model of the paper's sizes."""
    body = jsoft.body.default()
    params, _ = cached_model("default", pose_latent=10, pose_hidden=256, mesh_pcs=64, soft_latent=50,
                             soft_hidden=256, reg_hidden=256, poses=96)
    theta, trans = (np.asarray(a) for a in _motion(body.num_joints, 120))
    result = benchmark(params, body, viewer.Clip("synthetic", theta, trans), frames=300)
    print(json.dumps(result))
    assert result["fps_median"] >= 60.0, result


def _motion(k, frames):
    from test_export import synthetic_motion

    return synthetic_motion(k, frames, 60.0, 3)


# ---------------------------------------------------------------------------------------------
# the browser test

def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip(f"headless Chromium is needed for the demo test: {CHROMIUM_INSTALL}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DevTools:
    """The smallest Chrome DevTools protocol client: send a command, wait for its answer."""

    def __init__(self, url: str):
        from websockets.sync.client import connect

        self.ws = connect(url, max_size=None, open_timeout=15)
        self.ids = itertools.count(1)

    def call(self, method: str, **params):
        i = next(self.ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=30))
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def eval(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return result["result"].get("value")

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def wait(self, expression: str, timeout: float = 30.0, what: str = ""):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            value = self.eval(expression)
            if value:
                return value
            time.sleep(0.2)
        raise AssertionError(f"timed out waiting for {what or expression}")

    def key(self, key: str, code: int) -> None:
        for kind in ("rawKeyDown", "keyUp"):
            self.call("Input.dispatchKeyEvent", type=kind, key=key, code=key, windowsVirtualKeyCode=code)


def open_page(url: str, tmp_path: Path):
    """(chromium process, DevTools client of its page) for `url`; the caller terminates the process."""
    chromium = _chromium()
    pytest.importorskip("websockets", reason="the DevTools client needs websockets: pip install viser==1.1.1")
    devtools_port = _free_port()
    profile = tempfile.mkdtemp(dir=tmp_path)
    browser = subprocess.Popen([chromium, *CHROMIUM_FLAGS, f"--remote-debugging-port={devtools_port}",
                                f"--user-data-dir={profile}", url],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 30
    while True:
        if time.monotonic() > end:
            browser.terminate()
            raise AssertionError("chromium's DevTools did not answer")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{devtools_port}/json/list", timeout=2) as r:
                page = next((t for t in json.load(r) if t["type"] == "page"), None)
            if page is not None:
                return browser, DevTools(page["webSocketDebuggerUrl"])
        except OSError:
            pass
        time.sleep(0.2)


STATUS = ("(() => { const m = document.body.innerText.match(/crc ([0-9a-f]{8})/);"
          " return m ? m[1] : null; })()")
BIGGEST_CANVAS = ("(() => { const cs = Array.from(document.querySelectorAll('canvas'));"
                  " const c = cs.sort((a, b) => b.clientWidth * b.clientHeight - a.clientWidth * a.clientHeight)[0];"
                  " return c && c.clientWidth > 100 && c.clientHeight > 100"
                  " ? [c.clientWidth, c.clientHeight] : null; })()")


def _keep(name: str, img: np.ndarray) -> None:
    """Save a screenshot to $JSOFT_SCREENSHOTS (when set) for a person to look at."""
    folder = os.environ.get("JSOFT_SCREENSHOTS")
    if folder:
        from PIL import Image

        Path(folder).mkdir(parents=True, exist_ok=True)
        Image.fromarray(img.astype(np.uint8)).save(Path(folder) / f"{name}.png")


def _scene(img: np.ndarray) -> np.ndarray:
    """The 3D view's part of a screenshot: left of the GUI panel, below the notification toast."""
    h, w, _ = img.shape
    return img[int(0.25 * h):, : int(0.6 * w)].astype(np.int32)


def test_demo_in_headless_chromium(tmp_path, toy_setup):
    pytest.importorskip("viser", reason="the demo needs viser: pip install viser==1.1.1")
    _chromium()
    _, _, clips = toy_setup
    run = write_run(tmp_path / "run")
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    server = subprocess.Popen([sys.executable, "-m", "experiments.run", "demo", "--run", str(run), "--port", str(port),
                               "--clips", str(clips), "--clip", "sway"], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    browser = None
    try:
        line = ""
        end = time.monotonic() + 60
        while "jsoft demo:" not in line:
            line = server.stdout.readline()
            assert line or server.poll() is None, "the demo exited before it was ready"
            assert time.monotonic() < end, "the demo did not start within 60 s"
        assert f":{port}" in line
        browser, cdp = open_page(f"http://127.0.0.1:{port}/", tmp_path)
        cdp.wait(BIGGEST_CANVAS, what="the 3D canvas")
        first = cdp.wait(STATUS, what="the mesh checksum in the GUI")
        time.sleep(2.0)  # let a few frames play and draw
        playing = cdp.screenshot()
        _keep("demo_playing", playing)
        scene = _scene(playing)
        assert scene.std() > 5, "the screenshot is blank"
        body_pixels = np.mean(np.abs(scene - scene[0, 0]).sum(-1) > 60)
        assert body_pixels > 0.002, f"nothing but background in the 3D view ({body_pixels:.4f})"
        assert cdp.eval(STATUS) != first, "the motion does not play"

        # Pause, then move the first shape slider to its end with the keyboard.
        cdp.eval("Array.from(document.querySelectorAll('button')).find(b => b.innerText.trim() == 'Pause').click()")
        cdp.wait("Array.from(document.querySelectorAll('button')).some(b => b.innerText.trim() == 'Play')", what="Play")
        time.sleep(0.6)
        before = cdp.eval(STATUS)
        time.sleep(0.6)
        assert cdp.eval(STATUS) == before, "the mesh still changes while paused"
        shot = cdp.screenshot()
        _keep("demo_paused", shot)
        shot_before = _scene(shot)
        # The beta sliders are the ones from -3 to 3; the first is beta 0.
        focus = ("(() => { const s = Array.from(document.querySelectorAll('[role=slider]'))"
                 ".filter(e => e.getAttribute('aria-valuemin') == '-3'); s[0].focus(); return s.length; })()")
        assert cdp.eval(focus) >= 1
        cdp.key("End", 35)
        after = cdp.wait(f"(() => {{ const c = {STATUS}; return c && c != '{before}' ? c : null; }})()", 15,
                         "a new mesh after moving the slider")
        assert "beta +3.00" in cdp.eval("document.body.innerText")
        time.sleep(1.0)
        shot = cdp.screenshot()
        _keep("demo_beta0_max", shot)
        shot_after = _scene(shot)
        changed = np.mean(np.abs(shot_after - shot_before).sum(-1) > 30)
        assert changed > 0.001, f"the picture did not change with the slider ({changed:.4f})"
        assert after != before
    finally:
        if browser is not None:
            browser.terminate()
            browser.wait(10)
        server.terminate()
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            server.kill()


# ---------------------------------------------------------------------------------------------
# the exported glTF in a standard player: three.js (GLTFLoader + AnimationMixer) in headless Chromium

THREE_PAGE = """<!doctype html><html><body style="margin:0">
<script type="importmap">{"imports": {"three": "./node_modules/three/build/three.module.js",
  "three/addons/": "./node_modules/three/examples/jsm/"}}</script>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
const renderer = new THREE.WebGLRenderer({preserveDrawingBuffer: true});
renderer.setSize(480, 480); document.body.appendChild(renderer.domElement);
const scene = new THREE.Scene(); scene.background = new THREE.Color(0xffffff);
scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
const camera = new THREE.PerspectiveCamera(40, 1, 0.1, 100);
new GLTFLoader().load("a.glb", (gltf) => {
  scene.add(gltf.scene);
  const mixer = new THREE.AnimationMixer(gltf.scene);
  for (const clip of gltf.animations) mixer.clipAction(clip).play();
  // Positions of vertex vi at time t in the meshes the player shows (scale > 0), after morphing.
  window.sample = (t, vi) => {
    mixer.setTime(t); gltf.scene.updateMatrixWorld(true);
    const out = [];
    gltf.scene.traverse((o) => { if (o.isMesh && o.scale.x > 0) {
      const v = new THREE.Vector3(); o.getVertexPosition(vi, v); o.localToWorld(v); out.push(v.toArray()); } });
    return out;
  };
  window.draw = (t) => {
    mixer.setTime(t); renderer.render(scene, camera);
    camera.position.set(0.3, 0.6, 2.2); camera.lookAt(0, 0.5, 0); renderer.render(scene, camera);
  };
  window.ready = {animations: gltf.animations.length, duration: gltf.animations[0].duration, revision: THREE.REVISION};
});
</script></body></html>"""


def _three_js(cache: Path) -> Path:
    npm = shutil.which("npm")
    if not npm:
        pytest.skip("npm is needed to fetch three.js for the glTF playback test: apt-get install -y nodejs npm")
    if not (cache / "node_modules" / "three" / "build" / "three.module.js").is_file():
        cache.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--prefix", str(cache), "three@0.187.0"],
                           capture_output=True, text=True, timeout=180)
        if r.returncode != 0:
            pytest.skip(f"npm install three failed: {r.stderr.strip()[-300:]}")
    return cache


def test_glb_plays_in_three_js(tmp_path):
    """The exported animation, played by three.js's loader and mixer, puts every vertex where the PC2 does."""
    import functools
    import http.server
    import threading

    from jsoft.viz import export as E

    _chromium()
    cache = Path(os.environ.get("JSOFT_CACHE", Path.home() / ".cache" / "jsoft")) / "three"
    site = tmp_path / "site"
    site.mkdir()
    (site / "node_modules").symlink_to(_three_js(cache) / "node_modules")
    body = toy_body()
    rng = np.random.default_rng(0)
    frames = np.asarray(body.template)[None] + 0.02 * np.cumsum(rng.normal(size=(9, body.num_vertices, 3)), 0)
    frames = frames.astype(np.float32)
    E.write_glb(site / "a.glb", frames, np.asarray(body.faces), fps=60.0, max_targets=3)  # 3 chunks
    (site / "index.html").write_text(THREE_PAGE)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(site))
    handler.log_message = lambda *a: None
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    browser = None
    try:
        browser, cdp = open_page(f"http://127.0.0.1:{httpd.server_port}/index.html", tmp_path)
        ready = cdp.wait("window.ready || null", 30, "three.js to load the .glb")
        assert ready["animations"] == 1 and abs(ready["duration"] - 8 / 60) < 1e-6
        for t in np.arange(0, 8.01, 0.5):  # keys and half-way between them, across chunk boundaries
            for vi in (0, 100, body.num_vertices - 1):
                shown = cdp.eval(f"window.sample({t / 60.0}, {vi})")
                assert len(shown) == 1, f"{len(shown)} meshes visible at frame {t}"
                i, w = int(np.floor(t)), t - np.floor(t)
                want = frames[i, vi] * (1 - w) + frames[min(i + 1, 8), vi] * w
                np.testing.assert_allclose(shown[0], want, atol=1e-5)
        cdp.eval("window.draw(0.05)")
        img = cdp.screenshot().astype(np.int32)
        _keep("three_js", img)
        assert np.mean(np.abs(img - 255).sum(-1) > 60) > 0.01, "three.js drew nothing"
    finally:
        if browser is not None:
            browser.terminate()
            browser.wait(10)
        httpd.shutdown()
