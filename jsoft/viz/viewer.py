"""An interactive web viewer (viser): a body whose soft tissue the trained model drives live.

    player = Player(params, body, [load_clip(jsoft.motion.find_clip("02_01"), body)])
    serve(player, port=8080)          # http://127.0.0.1:8080, blocks until Ctrl-C

The model runs frame by frame in the server, as a game loop would: each displayed frame is one call of
a function jitted once,
    frame(params, body, carry, theta_t, trans_t, beta, soft) -> (carry, vertices (V, 3), |Delta| (V,))
= `jsoft.stream_step` (pose encoder, causal descriptor, GRU regressor, soft-tissue decoder) then
skinning, with beta, the soft-tissue switch (0 or 1, multiplying the offsets) and the motion frame as
ARGUMENTS, so moving a shape slider never recompiles. The causal descriptor sees no future frame: its
derivatives are backward differences where `jsoft.descriptor` takes central ones (see
`jsoft.models.descriptor.causal_step`). The GUI shows the model's evaluation rate (frames per second
of `frame`, measured around each call with the result ready, i.e. stream step + skinning, not the
browser's drawing) and the display rate.

The carry holds the soft tissue's history, so a shape change takes effect from the next frame on, as in
the paper's demo; while paused, the current frame is re-evaluated from the carry before it.
Motion plays at 60 fps in real time; when the machine falls behind, several model frames run per
display frame (every frame still goes through the GRU) and the display drops the ones in between.

viser 1.1 meshes carry one colour, so the colour map of the offset magnitude is drawn as `BANDS`
meshes, one per colour band (faces binned by their mean |Delta|), updated every frame.
Units: metres, Y up, +Z forward (the scene's up direction is set to +Y); colours in mm of |Delta|.
"""
from __future__ import annotations

import dataclasses
import threading
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

import jsoft
from jsoft.body import Body, skin
from jsoft.errors import InputError, JsoftError
from jsoft.motion import PIPELINE_FPS, clip_name, read_motion
from jsoft.viz.export import colormap

FPS = PIPELINE_FPS  # the model's rate, and the playback rate
BANDS = 8
CLAY = (184, 188, 204)


@dataclasses.dataclass(frozen=True)
class Clip:
    """A motion on the body's rig at 60 fps: theta (T, K, 3), trans (T, 3) metres."""

    name: str
    theta: np.ndarray
    trans: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.theta.shape[0])


def load_clip(path, body: Body, *, max_frames: int | None = None) -> Clip:
    """A clip ready to play: the motion at 60 fps on the body's rig (`jsoft.motion.read_motion`)."""
    theta, trans = read_motion(path, body, fps=FPS, max_frames=max_frames)
    return Clip(clip_name(path), theta, trans)


def _frame(params, body, carry, theta_t, trans_t, beta, soft):
    """One model frame: (carry, vertices (V, 3), offset magnitude (V,) metres)."""
    carry, offsets = jsoft.stream_step(params, carry, theta_t, trans_t, beta, FPS)  # reads its num_betas of beta
    offsets = offsets * soft
    verts = skin(body, beta, theta_t, trans_t, offsets)
    return carry, verts, jnp.linalg.norm(offsets, axis=-1)


frame_fn = jax.jit(_frame)


def check_model(params, body: Body, where=None) -> None:
    """InputError when the model's decoder does not output this body's vertices or its beta size."""
    v = jsoft.num_vertices(params)
    if v != body.num_vertices:
        raise InputError(where, f"the model outputs {v} vertices but the body has {body.num_vertices}",
                         "the body the model was trained on (the run's config.yaml `body`)")
    b = jsoft.num_betas(params)
    if b > body.num_betas:
        raise InputError(where, f"the model takes {b} shape parameters, the body has {body.num_betas}",
                         "the body the model was trained on")


class Player:
    """The demo's state machine: clip, frame index, streaming carry, beta and switches; no GUI in here.

    `tick(now)` advances the motion in real time (60 fps) and returns True when there is a new mesh;
    `vertices`, `magnitude` hold the last evaluated frame; `model_ms` is a running median of the
    evaluation time of one frame.
    """

    def __init__(self, params, body: Body, clips: list[Clip], beta=None):
        if not clips:
            raise InputError(None, "no motion clips", "at least one clip")
        check_model(params, body)
        self.params, self.body = jsoft.for_inference(params), body  # folded decoder: the fast inference form
        self.num_betas = body.num_betas
        self.clips = {c.name: c for c in clips}
        self.clip = clips[0]
        self.beta = np.zeros(self.num_betas, np.float32)
        if beta is not None:
            beta = np.asarray(beta, np.float32).reshape(-1)[:self.num_betas]
            self.beta[:len(beta)] = beta
        self.soft = True
        self.playing = True
        self.lock = threading.RLock()
        self._times: list[float] = []
        self.evaluated = 0
        self.restart()

    def add_clip(self, clip: Clip) -> None:
        with self.lock:
            self.clips[clip.name] = clip

    def select(self, name: str) -> None:
        with self.lock:
            self.clip = self.clips[name]
            self.restart()

    def restart(self) -> None:
        """Frame 0 of the clip with the initial carry (the start of a sequence)."""
        with self.lock:
            self.t = 0
            self.carry_before = jsoft.stream_init(self.params)
            self._clock = None
            self._evaluate()

    def set_beta(self, index: int, value: float) -> None:
        with self.lock:
            beta = self.beta.copy()
            beta[index] = value
            self.beta = beta
            if not self.playing:
                self._evaluate()

    def set_soft(self, on: bool) -> None:
        with self.lock:
            self.soft = bool(on)
            if not self.playing:
                self._evaluate()

    def set_playing(self, on: bool) -> None:
        with self.lock:
            self.playing = bool(on)
            self._clock = None

    def _evaluate(self) -> None:
        """Evaluate frame t from the carry before it (keeps that carry, so a paused frame can be redone)."""
        c = self.clip
        t0 = time.perf_counter()
        carry, verts, mag = frame_fn(self.params, self.body, self.carry_before, c.theta[self.t], c.trans[self.t],
                                     self.beta, jnp.float32(1.0 if self.soft else 0.0))
        verts, mag = np.asarray(verts), np.asarray(mag)  # waits for the result
        self._times = (self._times + [time.perf_counter() - t0])[-120:]
        self.evaluated += 1
        self.carry_after, self.vertices, self.magnitude = carry, verts, mag

    def advance(self) -> None:
        """Evaluate the next frame (frame 0 with the initial carry after the clip's last)."""
        self.t += 1
        if self.t >= self.clip.num_frames:  # loop: a new sequence starts from the initial carry
            self.t = 0
            self.carry_before = jsoft.stream_init(self.params)
        else:
            self.carry_before = self.carry_after
        self._evaluate()

    def tick(self, now: float, max_catch_up: int = 8) -> bool:
        """Advance to the frame due at `now` (seconds, monotonic); True when a new frame was evaluated."""
        with self.lock:
            if not self.playing:
                return False
            if self._clock is None:
                self._clock = (now, self.t)
                return False
            start, t_start = self._clock
            due = int((now - start) * FPS) + t_start - self.t
            if due <= 0:
                return False
            if due > max_catch_up:  # fell far behind (e.g. a clip was loading): drop time, not frames
                self._clock = (now - max_catch_up / FPS, self.t)
                due = max_catch_up
            for _ in range(due):
                self.advance()
                if self.t == 0:
                    self._clock = (now, 0)
                    break
            return True

    @property
    def model_ms(self) -> float:
        return 1000.0 * float(np.median(self._times)) if self._times else float("nan")


def band_meshes(vertices, faces, magnitude, vmax: float, bands: int = BANDS):
    """Split a mesh by colour band: [(vertices (n, 3), faces (m, 3), rgb)] per band, faces binned by the
    mean magnitude of their vertices over [0, vmax]; vertices compacted to those the band uses (an empty
    band gets one degenerate triangle)."""
    face_mag = magnitude[faces].mean(1)
    band = np.clip((face_mag / max(vmax, 1e-12) * bands).astype(np.int64), 0, bands - 1)
    colours = colormap((np.arange(bands) + 0.5) / bands, 0.0, 1.0)
    out = []
    for b in range(bands):
        fb = faces[band == b]
        if len(fb) == 0:
            out.append((vertices[:1], np.zeros((1, 3), np.uint32), tuple(int(x) for x in colours[b])))
            continue
        used, inverse = np.unique(fb, return_inverse=True)
        out.append((vertices[used], inverse.reshape(-1, 3).astype(np.uint32), tuple(int(x) for x in colours[b])))
    return out


def mesh_digest(vertices) -> str:
    """A short checksum of the float32 vertex bytes (what the server last sent)."""
    return f"{zlib.crc32(np.ascontiguousarray(vertices, np.float32).tobytes()):08x}"


def serve(player: Player, clip_paths: dict | None = None, *, host: str = "127.0.0.1", port: int = 8080,
          num_sliders: int = 4, max_frames: int | None = None, vmax_mm: float | None = None, follow: bool = True,
          stop: threading.Event | None = None, on_ready=None) -> None:
    """Run the viewer until `stop` is set (or Ctrl-C).

    clip_paths {name: path}: more clips for the dropdown, loaded (and cached) when first chosen, cut to
    `max_frames`. vmax_mm: top of the colour scale (default: twice the 99th percentile of |Delta| at
    frame 0, at least 1 mm). follow: keep the body centred (the floor grid moves instead). on_ready(port)
    is called once the server listens.
    """
    try:
        import viser
    except ImportError:
        raise JsoftError("the demo needs viser: pip install 'viser==1.1.1' (or pip install -e '.[demo]')") from None
    stop = stop or threading.Event()
    clip_paths = dict(clip_paths or {})
    names = list(dict.fromkeys(list(player.clips) + list(clip_paths)))
    body, faces = player.body, np.asarray(player.body.faces, np.uint32)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.scene.set_up_direction("+y")
    rest = np.asarray(body.template)
    lo, hi = rest.min(0), rest.max(0)
    height = float(hi[1] - lo[1])
    centre = (lo + hi) / 2
    server.initial_camera.position = (centre[0] + 0.6 * height, centre[1] + 0.15 * height, centre[2] + 1.6 * height)
    server.initial_camera.look_at = tuple(centre)
    grid = server.scene.add_grid("/floor", width=8 * height, height=8 * height, plane="xz",
                                 cell_size=0.25 * height, section_size=height)
    body_mesh = server.scene.add_mesh_simple("/body", player.vertices, faces, color=CLAY)
    band_handles = [server.scene.add_mesh_simple(f"/bands/{b}", player.vertices[:1], np.zeros((1, 3), np.uint32),
                                                 color=CLAY, visible=False) for b in range(BANDS)]
    if vmax_mm is None:
        vmax_mm = max(1.0, float(np.percentile(1000 * player.magnitude, 99)) * 2.0)

    gui = server.gui
    gui.add_markdown("**jsoft**: soft tissue regressed live from motion and shape")
    clip_dd = gui.add_dropdown("motion", names, initial_value=player.clip.name)
    play_btn = gui.add_button("Pause")
    restart_btn = gui.add_button("Restart")
    soft_cb = gui.add_checkbox("soft tissue", True)
    colour_cb = gui.add_checkbox("colour map |offset|", False)
    vmax_sl = gui.add_slider("colour max (mm)", min=0.5, max=100.0, step=0.5,
                             initial_value=float(min(100.0, round(2 * vmax_mm) / 2)))
    follow_cb = gui.add_checkbox("follow the body", follow)
    sliders = []
    for i in range(min(num_sliders, player.num_betas)):
        s = gui.add_slider(f"beta {i}", min=-3.0, max=3.0, step=0.05, initial_value=float(player.beta[i]))
        sliders.append(s)
    status = gui.add_markdown("starting")
    legend = gui.add_markdown("", visible=False)
    dirty = threading.Event()
    dirty.set()

    def on_clip(_):
        name = clip_dd.value
        if name not in player.clips:
            status.content = f"loading {name} ..."
            try:
                player.add_clip(load_clip(clip_paths[name], body, max_frames=max_frames))
            except JsoftError as err:
                status.content = f"cannot load {name}: {err}"
                return
        player.select(name)
        dirty.set()

    def on_play(_):
        player.set_playing(not player.playing)
        play_btn.label = "Pause" if player.playing else "Play"

    def on_restart(_):
        player.restart()
        dirty.set()

    def on_slider(i):
        def cb(_):
            player.set_beta(i, sliders[i].value)
            dirty.set()
        return cb

    clip_dd.on_update(on_clip)
    play_btn.on_click(on_play)
    restart_btn.on_click(on_restart)
    soft_cb.on_update(lambda _: (player.set_soft(soft_cb.value), dirty.set()))
    colour_cb.on_update(lambda _: dirty.set())
    vmax_sl.on_update(lambda _: dirty.set())
    follow_cb.on_update(lambda _: dirty.set())
    for i, s in enumerate(sliders):
        s.on_update(on_slider(i))

    shown_at: list[float] = []
    last = {"digest": "", "colour": False, "status": 0.0}

    def show() -> None:
        """Send the player's current frame: one clay mesh, or the colour bands."""
        with player.lock:
            verts, mag, root = player.vertices, player.magnitude, player.clip.trans[player.t]
        follow_on, colour_on = follow_cb.value, colour_cb.value
        shift = np.array([root[0], 0.0, root[2]], np.float32) if follow_on else np.zeros(3, np.float32)
        shown = verts - shift  # "follow": the body stays in view, the floor grid moves under it
        last["digest"] = mesh_digest(verts)
        cell = 0.25 * height
        with server.atomic():
            grid.position = (-(root[0] % cell), 0.0, -(root[2] % cell)) if follow_on else (0.0, 0.0, 0.0)
            if colour_on:
                bands = band_meshes(shown, faces, 1000 * mag, vmax_sl.value)
                for h, (v, f, rgb) in zip(band_handles, bands, strict=True):
                    h.vertices, h.faces, h.color = v, f, rgb
            else:
                body_mesh.vertices = shown
            if colour_on != last["colour"]:
                body_mesh.visible = not colour_on
                for h in band_handles:
                    h.visible = colour_on
                legend.visible = colour_on
        last["colour"] = colour_on

    def status_text() -> str:
        span = shown_at[-1] - shown_at[0] if len(shown_at) > 1 else 0.0
        display = (len(shown_at) - 1) / span if span > 0 else 0.0
        ms = player.model_ms
        lo_v, hi_v = player.vertices.min(0), player.vertices.max(0)
        clip = player.clip
        return (f"**model** {1000.0 / ms:,.0f} fps ({ms:.2f} ms per frame: step + skinning)  \n"
                f"**display** {display:.0f} fps · frame {player.t + 1} / {clip.num_frames} · {clip.name}  \n"
                f"**mesh** height {hi_v[1] - lo_v[1]:.3f} m · width {hi_v[0] - lo_v[0]:.3f} m"
                f" · crc {last['digest']}  \n"
                f"**beta** {' '.join(f'{b:+.2f}' for b in player.beta[:len(sliders)])}")

    if on_ready is not None:
        on_ready(server.get_port())
    try:
        while not stop.is_set():
            now = time.perf_counter()
            if player.tick(now) or dirty.is_set():
                dirty.clear()
                show()
                shown_at = (shown_at + [now])[-60:]
            if now - last["status"] > 0.25:
                last["status"] = now
                status.content = status_text()
                legend.content = f"colour: |offset| 0 mm (purple) to {vmax_sl.value:g} mm (yellow)"
            time.sleep(max(0.0, 1.0 / FPS - (time.perf_counter() - now)))
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()

