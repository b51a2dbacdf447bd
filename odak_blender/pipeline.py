"""The main job: load a scene, trace it in the core, build it in Blender, render, write.

`run()` is what `python -m odak_blender render|trace` calls; it is also usable from
Python and from Blender's own Python. The outputs are one set: a run writes all of them
into a temporary folder inside `out` and moves them in only at the end, so a failed or
interrupted run leaves every earlier output as it was (see `OutputSet`, `Interrupts`).
"""
import contextlib
import json
import math
import os
import re
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from importlib import resources

import torch

from core import coherent, distributed
from core.elements import D_LINE, Lens, paraxial
from core.scene import trace
from core.scene_file import load_scene
from core.tools import save_image, write_atomic


def builtin_scenes():
    """{name: path} of the scenes shipped in odak_blender/scenes: 'default' first, then by name."""
    folder = resources.files("odak_blender") / "scenes"
    found = sorted((p for p in folder.iterdir() if p.name.endswith(".toml")), key=lambda p: (p.name != "default.toml", p.name))
    return {p.name[:-5]: str(p) for p in found}


def resolve_scene(name_or_path):
    if name_or_path is None:
        return builtin_scenes()["default"]
    scenes = builtin_scenes()
    if name_or_path in scenes and not os.path.exists(name_or_path):
        return scenes[name_or_path]
    return name_or_path


def lens_properties(scene):
    """`{name: {efl, bfl, ffl, f_number}}` of each lens element (`core.elements.paraxial`, at the
    d line, 587.56 nm, in air), in scene units; {} for a scene without lenses. A figure that is
    not finite (a lens of zero power has no focus) is None."""
    out = {}
    for element in scene.elements:
        if isinstance(element, Lens):
            with torch.no_grad():
                first = paraxial(element, D_LINE)
            values = {key: float(first[key]) for key in ("efl", "bfl", "ffl", "f_number")}
            out[element.name] = {key: (v if math.isfinite(v) else None) for key, v in values.items()}
    return out


def _lens_figure(lenses):
    def text(value, digits=6):
        return "none" if value is None else f"{value:.{digits}g}"

    return "; ".join(f"{name}: EFL {text(p['efl'])}, BFL {text(p['bfl'])}, FFL {text(p['ffl'])}, "
                     f"f/{text(p['f_number'], 4)}" for name, p in lenses.items()) + " (paraxial, 587.56 nm)"


def spot(image, detector):
    """`{power, centroid [x, y], rms_radius}` of a detector image `[H, W]`: its total power, the
    power-weighted centre of its pixels in the detector's frame (x along `right`, y along `up`,
    scene units, 0 at the centre) and the RMS distance of the power from that centre (None for an
    empty image). Pixel-binned: exact to within a pixel's size / sqrt(6) per axis."""
    image = image.detach().double().cpu()
    height, width = image.shape
    w, h = (float(v) for v in detector.size)
    x = (torch.arange(width, dtype=torch.float64) + 0.5 - width / 2) * (w / width)
    y = (height / 2 - torch.arange(height, dtype=torch.float64) - 0.5) * (h / height)
    power = float(image.sum())
    if not power > 0:
        return {"power": power, "centroid": None, "rms_radius": None}
    cx, cy = float((image.sum(0) * x).sum()) / power, float((image.sum(1) * y).sum()) / power
    r2 = float((image * ((x[None, :] - cx) ** 2 + (y[:, None] - cy) ** 2)).sum()) / power
    return {"power": power, "centroid": [cx, cy], "rms_radius": r2 ** 0.5}


def spots(scene, result):
    """`{wavelength: spot}` on the detector: one entry per wavelength of the trace (its
    per-wavelength images, `result.spectral`), or one for the whole image where the rays
    carry one wavelength or none; {} without a detector. `run` reports them for scenes with
    a lens element (what focuses a spot)."""
    if scene.detector is None or result.image is None:
        return {}
    if result.spectral is None:
        wavelengths = {float(s.wavelength) for s in scene.sources}
        key = f"{wavelengths.pop():g}" if len(wavelengths) == 1 else "all"
        return {key: spot(result.image, scene.detector)}
    return {f"{w:g}": spot(image, scene.detector) for w, image in result.spectral.items()}


def _spot_figure(found):
    parts = [f"{w} nm {s['rms_radius']:.4g}" if s["rms_radius"] is not None else f"{w} nm (nothing detected)"
             for w, s in found.items()]
    return "RMS radius " + ", ".join(parts) + " (scene units, about each spot's centroid)"


def _wave_figure(stats, measured):
    """The coherent trace's line: its field method and each measured figure beside the formula's."""
    parts = [f"{stats['field']} field" + (f" from {stats['huygens_samples']:,} secondary sources "
                                         f"{stats['huygens_distance']:.6g} before the detector"
                                         if stats["field"] == "huygens" else "")]
    names = {"fringe_spacing": "fringe spacing", "first_dark_ring": "first dark ring",
             "encircled_energy_first_ring": "energy inside it"}
    for key, label in names.items():
        if key in measured:
            value, expected = measured[key], measured.get(f"{key}_expected")
            text = "not found" if value is None else f"{value:.6g}"
            if expected is not None and value is not None:
                text += f" (formula {expected:.6g}, {100 * (value / expected - 1):+.2f} %)"
            parts.append(f"{label} {text}")
    return "; ".join(parts)


class Stage:
    """Times a stage; when it runs longer than a second, shows a ticking line on stderr."""

    def __init__(self, name, log, quiet=False):
        self.name, self.log, self.quiet = name, log, quiet
        self.seconds, self.figure = 0.0, ""
        self.done = self.total = None

    def advance(self, done, total):
        """Progress of the stage (`done` of `total` rays): the ticking line shows it and the time left."""
        self.done, self.total = done, total

    def __enter__(self):
        self.start = time.perf_counter()
        self._stop = threading.Event()
        if not self.quiet and sys.stderr.isatty():
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()
        elif not self.quiet:
            self._thread = threading.Thread(target=self._note, daemon=True)
            self._thread.start()
        return self

    def _tick(self):
        while not self._stop.wait(1.0):
            elapsed = time.perf_counter() - self.start
            line = f"\r  {self.name} ... {elapsed:.0f} s"
            done, total = self.done, self.total
            if done and total:
                left = elapsed * (total - done) / done
                bar = "#" * round(20 * done / total)
                line += f" [{bar:<20}] {done / total:4.0%} of {total:,} rays, about {left:.0f} s left"
            sys.stderr.write(line + "   ")
            sys.stderr.flush()

    def _note(self):
        if not self._stop.wait(1.0):
            sys.stderr.write(f"  {self.name} ... (running)\n")
            sys.stderr.flush()

    def __exit__(self, kind, value, traceback):
        self._stop.set()
        self.seconds = time.perf_counter() - self.start
        if not self.quiet and sys.stderr.isatty() and self.seconds >= 1.0:
            sys.stderr.write("\r" + " " * 100 + "\r")
        if kind is None:
            self.log.append({"stage": self.name, "seconds": self.seconds, "figure": self.figure})
            if not self.quiet:
                print(f"{self.name:<10} {self.seconds:8.3f} s   {self.figure}", flush=True)
        return False


MAX_RENDER_SIDE = 8192
MAX_RENDER_PIXELS = MAX_RENDER_SIDE * MAX_RENDER_SIDE  # a render beyond this is refused before any work
MEMORY_BUDGET = 2e9  # bytes: the trace's working memory (`core.tracer.trace`'s `memory`; --memory)


class OutputError(ValueError):
    """An output that cannot be written (the folder or one of its files): the message names the
    path, what was expected there and what was found. Raised before any work starts."""


RUN_PREFIX = ".odak-blender-run-"   # the temporary folder of a run inside `out`: RUN_PREFIX<pid>-<host>-<random>
STALE_SECONDS = 24 * 3600           # a run folder this old is a leftover whoever made it


def _host():
    return re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname() or "host")[:64]


def _process_gone(pid):
    """True where no process `pid` runs on this machine; False where one does or where it cannot be
    told (on Windows `os.kill` would end the process instead of probing it)."""
    if os.name != "posix" or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:
        return False
    return False


def _stale(path, name):
    """Whether `name` in an output folder is a run folder left behind by a run that was killed
    (kill -9, a crash, a power cut): made by a process of this machine that is no longer running,
    or last changed more than STALE_SECONDS ago (a reused process id, another machine)."""
    try:
        if time.time() - os.lstat(path).st_mtime > STALE_SECONDS:
            return True
    except OSError:
        return False
    pid, _, rest = name[len(RUN_PREFIX):].partition("-")
    host = rest[:-9] if len(rest) > 9 and rest[-9] == "-" else None
    return pid.isdigit() and int(pid) != os.getpid() and host == _host() and _process_gone(int(pid))


def _found(path):
    if os.path.isdir(path):
        return "a folder"
    if os.path.isfile(path):
        return "a file"
    if os.path.islink(path):
        return "a broken link"
    return "something that is neither a file nor a folder"


class OutputSet:
    """The outputs of one run, written as one set.

    `open()` checks the output folder (`out`) and the names the run writes in it before any
    work starts (OutputError where one cannot be written), creates `out` if needed, removes
    run folders left behind by killed runs (`_stale`) and creates this run's temporary folder
    (`RUN_PREFIX...`, hidden, in `out`: the same file system, so the final moves are renames).
    The run writes every file into it (`path(name)`); `commit()` then moves them into `out`
    one `os.replace` each (undone where one of them fails, so the set is old or new, not
    mixed) and `close()` removes the temporary folder. A run that fails or is interrupted never
    commits: `close(ok=False)` (or `abandon()` from the interrupt watcher) removes the
    temporary folder, and any folders `open()` had to create, and leaves `out` as it was.
    """

    def __init__(self, out, names):
        self.out, self.names = os.fspath(out), tuple(names)
        self.folder, self.created = None, []
        self.lock, self.committing = threading.Lock(), False

    def check(self):
        out = self.out
        if not out:
            raise OutputError("--out: expected an output folder, got an empty path")
        if os.path.lexists(out):
            if not os.path.isdir(out):
                raise OutputError(f"--out {out}: expected a folder to write the outputs into, found {_found(out)}")
            for name in self.names:
                path = os.path.join(out, name)
                if os.path.lexists(path) and not os.path.isfile(path):
                    raise OutputError(f"{path}: expected a file to replace (or nothing), found {_found(path)}; "
                                      f"remove or rename it, or choose another --out")
            if not os.access(out, os.W_OK | os.X_OK):
                raise OutputError(f"--out {out}: expected a folder this user can write into, found one without "
                                  f"write permission")
            return
        parent = os.path.dirname(os.path.abspath(out))
        while not os.path.lexists(parent):
            parent = os.path.dirname(parent)
        if not os.path.isdir(parent):
            raise OutputError(f"--out {out}: expected a folder (or a path where one can be made), but {parent} is "
                              f"{_found(parent)}")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputError(f"--out {out}: expected a folder that can be created, but this user cannot write "
                              f"into {parent}")

    def open(self):
        self.check()
        out = self.out
        missing = []
        folder = os.path.abspath(out)
        while not os.path.lexists(folder):
            missing.append(folder)
            folder = os.path.dirname(folder)
        try:
            os.makedirs(out, exist_ok=True)
        except OSError as error:
            self._remove_created(reversed(missing))
            raise OutputError(f"--out {out}: expected a folder that can be created, could not create it: "
                              f"{error.strerror or error}") from None
        self.created = missing
        self._remove_stale()
        try:
            self.folder = tempfile.mkdtemp(dir=out, prefix=f"{RUN_PREFIX}{os.getpid()}-{_host()}-")
        except OSError as error:
            self._remove_created(self.created)
            raise OutputError(f"--out {out}: expected a folder this user can write into, could not create a file "
                              f"in it: {error.strerror or error}") from None
        return self

    def _remove_stale(self):
        try:
            names = os.listdir(self.out)
        except OSError:
            return
        for name in names:
            path = os.path.join(self.out, name)
            if name.startswith(RUN_PREFIX) and os.path.isdir(path) and not os.path.islink(path) and _stale(path, name):
                shutil.rmtree(path, ignore_errors=True)

    @staticmethod
    def _remove_created(folders):
        for folder in folders:  # innermost first; only folders still empty
            try:
                os.rmdir(folder)
            except OSError:
                break

    def path(self, name):
        """Where the run writes output `name` (a file of the set, in the temporary folder)."""
        if name not in self.names:
            raise ValueError(f"name: expected one of {self.names}, got {name!r}")
        return os.path.join(self.folder, name)

    def final(self, name):
        return os.path.join(self.out, name)

    def commit(self, written):
        """Move the files `written` (names) from the temporary folder into `out`; a name of the
        set this run did not write (detector.png for a scene without a detector) is removed from
        `out`, so no file of an earlier run stays beside the new ones. Where a move fails, the
        earlier files are put back (from hard links made first) and the error is raised."""
        with self.lock:
            self.committing = True  # from here on the interrupt watcher lets the run finish
        done = []
        try:
            for name in self.names:
                target, backup = self.final(name), os.path.join(self.folder, ".previous-" + name)
                existed = os.path.lexists(target)
                if name in written:
                    if existed:
                        try:
                            os.link(target, backup, follow_symlinks=False)
                        except (OSError, NotImplementedError):
                            backup = None
                    done.append((target, backup if existed else None, existed))
                    os.replace(self.path(name), target)
                elif existed:
                    os.replace(target, backup)
                    done.append((target, backup, True))
        except BaseException:
            for target, backup, existed in reversed(done):
                with contextlib.suppress(OSError):
                    if backup is not None and os.path.lexists(backup):
                        os.replace(backup, target)
                    elif not existed:
                        os.unlink(target)
            raise

    def close(self, ok=True):
        """Remove the temporary folder (and, after a failure, the folders `open()` created)."""
        if self.folder is not None:
            for _ in range(3):  # a writer may still add a file while it goes
                shutil.rmtree(self.folder, ignore_errors=True)
                if not os.path.lexists(self.folder):
                    break
            self.folder = None
        if not ok:
            self._remove_created(self.created)
            self.created = []

    def abandon(self):
        """From another thread: unless the commit has begun, remove the temporary folder and end
        the process at once with status 130 (128 + SIGINT), as a shell reports a Ctrl-C."""
        with self.lock:
            if self.committing:
                return
            self.close(ok=False)
            with contextlib.suppress(OSError):
                os.write(2, b"\ninterrupted: stopped; the earlier outputs are as they were\n")
            os._exit(130)


class Interrupts:
    """Ctrl-C (SIGINT) during a run, from the main thread.

    Python runs its SIGINT handler (KeyboardInterrupt) only between bytecodes of the main
    thread, and Cycles renders in C without returning to Python: a Ctrl-C during the render
    would wait for the render's end, and Blender then reports and drops the KeyboardInterrupt.
    Python's C-level handler also writes the signal's number to the wakeup fd
    (`signal.set_wakeup_fd`) as the signal arrives, so a watcher thread reading the other end
    of a socket pair learns of it at once, whatever the main thread is doing.

    exit_now: the watcher calls `outputs.abandon()`: the run's temporary folder goes and the
    process ends with status 130 within milliseconds (the command line). Otherwise it notes the
    signal and `check()` raises KeyboardInterrupt once Python runs again (after the render), so
    nothing is replaced. Where bytecode runs (the trace), Python's handler raises
    KeyboardInterrupt as usual. Installed only in the main thread, where SIGINT has Python's
    default handler (not where it is ignored or handled by the caller); the earlier wakeup fd is
    restored on exit (and sees the signals meanwhile).
    """

    def __init__(self, outputs, exit_now=False):
        self.outputs, self.exit_now = outputs, exit_now
        self.seen = threading.Event()
        self.active = False

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread() or \
                signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
            return self
        self.reader, self.writer = socket.socketpair()
        self.writer.setblocking(False)
        try:
            self.previous = signal.set_wakeup_fd(self.writer.fileno(), warn_on_full_buffer=False)
        except (ValueError, OSError):
            self.reader.close()
            self.writer.close()
            return self
        self.thread = threading.Thread(target=self._watch, name="odak-blender interrupts", daemon=True)
        self.thread.start()
        self.active = True
        return self

    def _watch(self):
        while True:
            try:
                data = self.reader.recv(256)
            except InterruptedError:
                continue
            except OSError:
                return
            if not data:
                return
            if self.previous >= 0:
                with contextlib.suppress(OSError):
                    os.write(self.previous, data)
            if int(signal.SIGINT) in data:
                self.seen.set()
                if self.exit_now:
                    self.outputs.abandon()

    def check(self):
        """Raise KeyboardInterrupt where a SIGINT came that Python did not act on (inside Blender)."""
        if self.seen.is_set():
            raise KeyboardInterrupt

    def __exit__(self, kind, value, traceback):
        if self.active:
            signal.set_wakeup_fd(self.previous)
            self.writer.close()  # the watcher reads the end of the stream and returns
            self.thread.join(5.0)
            self.reader.close()
            self.active = False
        return False


@contextlib.contextmanager
def _sigint_noted():
    """While the outputs are moved in (a few milliseconds): a Ctrl-C no longer stops the run,
    which is as good as done; Python's handler is set aside so no KeyboardInterrupt lands
    between two moves."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    signal.signal(signal.SIGINT, lambda number, frame: None)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def run(scene=None, out="out", samples=None, resolution=None, draw_rays=None, render=True, rays=None,
        quiet=False, dtype=None, exit_on_interrupt=False, memory=MEMORY_BUDGET, threads="auto", blend_only=False,
        image_npy=False, device="cpu"):
    """Trace (and render) a scene file or a built-in scene name; returns the summary dict.

    Writes into `out`: `detector.png` (if the scene has a detector), and when rendering
    `render.png` and `scene.blend`; always `summary.json`. The summary holds the trace's
    `stats`, `lenses` (the first-order properties of each lens element, `lens_properties`),
    `spots` (per wavelength: the detected power, centroid and RMS radius of the spot on the
    detector, `spots`), the stages with their times and figures, the outputs and, when
    rendering, `drawn` (per element: its Blender objects, their vertex and face counts and the
    measured largest distance of the drawing from the true surface, `build.drawn_figures`). The rays
    are streamed through the tracer in chunks that fit `memory` (bytes), whatever their
    number; on a terminal the trace stage shows its progress and the time left.

    The outputs are one set (`OutputSet`): checked before any work (OutputError: `out` is a
    file, an output name is a folder, the folder cannot be written), written into a temporary
    folder inside `out` and moved in at the end, so a run that fails or is interrupted leaves
    the earlier outputs as they were. Files get the user's normal mode (0o666 less the umask).
    A Ctrl-C (`Interrupts`) raises KeyboardInterrupt, during the render once Cycles returns;
    exit_on_interrupt=True (the command line) ends the process at once with status 130 instead.

    `blend_only` (with `render`): build the Blender scene and save `scene.blend` with its Cycles
    settings (samples, seed, resolution, the output `//render_####.png` beside the file) and its
    camera, but render nothing (a job for a render farm: `blender -b scene.blend -f 1`).
    `image_npy`: also write `detector.npy`, the detector image `[H, W]` (W per pixel, float64).
    `device`: where the trace runs ("cpu", "cuda", "cuda:1": `core.tracer.trace`'s); the
    result comes back to the CPU for the outputs and Blender.

    Sharded (launched by torchrun, several processes: `core.distributed`): every process
    loads the scene and traces its share of the rays; rank 0 gets the whole trace, writes the
    outputs and returns the summary, the other ranks write nothing and return their summary
    `{scene, file, stats, rank}`. The process group is joined here where it was not already
    (and left at the end).
    """
    joined = distributed.launched() and not distributed.active()
    if joined:
        distributed.init()
    try:
        if distributed.active() and distributed.rank() != 0:
            return _share(scene, draw_rays, render, rays, dtype, memory, threads, device)
        gate = _Gate()
        try:
            return _run(scene, out, samples, resolution, draw_rays, render, rays, quiet, dtype, exit_on_interrupt,
                        memory, threads, blend_only, image_npy, gate, device)
        except BaseException:
            gate.close()
            raise
    finally:
        if joined:
            distributed.close()


class _Gate:
    """Rank 0's word to the other ranks of a sharded `run` before the trace: go (its checks
    passed: `open()`), or stop (it failed before the trace: `close()`), so that they do not
    trace for nothing and wait on it; nothing without a process group."""

    def __init__(self):
        self.done = not distributed.active()

    def open(self):
        if not self.done:
            self.done = True
            if not distributed.agree(True):
                raise ValueError("another process of the sharded run failed before the trace (its error is above)")

    def close(self):
        if not self.done:
            self.done = True
            distributed.agree(False)


def _share(scene, draw_rays, render, rays, dtype, memory, threads, device="cpu"):
    """A rank other than 0 of a sharded `run`: the same scene and its share of the trace, no output."""
    path = resolve_scene(scene)
    try:
        scene_obj = _load(path, rays)
        keep = scene_obj.render.get("draw_rays", 200) if draw_rays is None else draw_rays
        if render and scene_obj.camera is None:
            raise ValueError(f"{path}: [camera]: missing; a scene needs a camera to render (or use `trace`)")
    except BaseException:
        distributed.agree(False)
        raise
    if not distributed.agree(True):  # rank 0 stopped before the trace (and says why)
        return {"scene": scene_obj.name, "file": path, "stats": None, "rank": distributed.rank()}
    with torch.no_grad():
        result = distributed.trace(scene_obj, keep_paths=scene_obj.drawn_rays(keep) if render and keep else 0,
                                   dtype=dtype, memory=memory, threads=threads, device=device)
    return {"scene": scene_obj.name, "file": path, "stats": result.stats, "rank": distributed.rank()}


def _load(path, rays):
    """The scene of file `path`, with `rays` rays per source where given."""
    scene_obj = load_scene(path)
    if rays is not None:
        for source in scene_obj.sources:
            try:
                source.set_count(int(rays))
            except ValueError as error:
                raise ValueError(f"--rays: {str(error).split(': ', 1)[-1]}") from None
    return scene_obj


def _run(scene, out, samples, resolution, draw_rays, render, rays, quiet, dtype, exit_on_interrupt, memory, threads,
         blend_only=False, image_npy=False, gate=None, device="cpu"):
    if blend_only and not render:
        raise ValueError("blend_only: a .blend file is written by `render` (render=True), not by `trace`")
    names = ("detector.png", "render.png", "scene.blend", "summary.json") if render else ("detector.png", "summary.json")
    if image_npy:
        names += ("detector.npy",)
    outputs = OutputSet(out, names)
    try:
        outputs.open()
        with Interrupts(outputs, exit_now=exit_on_interrupt) as interrupts:
            summary, written = _stages(outputs, scene, samples, resolution, draw_rays, render, rays, quiet, dtype,
                                       interrupts, memory, threads, blend_only, image_npy, gate, device)
            interrupts.check()
            with _sigint_noted():
                outputs.commit(written)
                outputs.close(ok=True)
                if not quiet:
                    for key, value in summary["outputs"].items():
                        print(f"  {key:<9} {value}")
    except BaseException:
        outputs.close(ok=False)
        raise
    return summary


def _stages(outputs, scene, samples, resolution, draw_rays, render, rays, quiet, dtype, interrupts, memory=None,
            threads="auto", blend_only=False, image_npy=False, gate=None, device="cpu"):
    """The work of `run`, every file written into the run's temporary folder. Returns the summary
    and the names of the files written."""
    log = []
    path = resolve_scene(scene)
    with Stage("load", log, quiet) as stage:
        scene_obj = _load(path, rays)
        stage.figure = f"{len(scene_obj.sources)} source(s), {len(scene_obj.elements)} element(s) from {path}"
    if any(isinstance(e, Lens) for e in scene_obj.elements):
        with Stage("lenses", log, quiet) as stage:
            lenses = lens_properties(scene_obj)
            stage.figure = _lens_figure(lenses)
    else:
        lenses = {}
    settings = dict(scene_obj.render)
    samples = samples or settings.get("samples", 32)
    keep = settings.get("draw_rays", 200) if draw_rays is None else draw_rays
    if render and scene_obj.camera is None:
        raise ValueError(f"{path}: [camera]: missing; a scene needs a camera to render (or use `trace`)")
    if render:
        width, height = resolution or (scene_obj.camera.width, scene_obj.camera.height)
        if width * height > MAX_RENDER_PIXELS:
            raise ValueError(f"{'--resolution' if resolution else 'camera.resolution'}: {width}x{height} is "
                             f"{width * height:,} pixels; the limit is {MAX_RENDER_PIXELS:,} ({MAX_RENDER_SIDE}x{MAX_RENDER_SIDE})")
    if gate is not None:
        gate.open()  # a sharded run: the other ranks trace from here
    with Stage("trace", log, quiet) as stage:
        with torch.no_grad():
            result = distributed.trace(scene_obj, keep_paths=scene_obj.drawn_rays(keep) if render and keep else 0,
                                       dtype=dtype, memory=memory, progress=stage.advance, threads=threads,
                                       device=device).to("cpu")
        s = result.stats
        shared = f" over {s['processes']} processes" if "processes" in s else ""
        stage.figure = (f"{s['rays']:,} rays{shared}; max |hit - surface| {s['max_surface_residual']:.2e}; "
                        f"power emitted {s['emitted_power']:.6g} = detected {s['detected_power']:.6g} + absorbed "
                        f"{s['absorbed_power']:.6g} + escaped {s['escaped_power']:.6g} + lost {s['lost_power']:.6g} "
                        f"(balance error {s['power_balance_error']:.1e})")
    written, drawn = {}, None
    if result.image is not None:
        with Stage("detector", log, quiet) as stage:
            image = result.image
            peak = float(image.max())
            # blender/_color.py is NumPy only: loaded by its path, so that a trace imports no bpy.
            from importlib import util
            spec = util.spec_from_file_location("odak_blender_detector_colors",
                                                os.path.join(os.path.dirname(os.path.abspath(__file__)), "blender", "_color.py"))
            colors = util.module_from_spec(spec)
            spec.loader.exec_module(colors)
            picture, scale, shown = colors.detector_picture(result, scene_obj.sources, settings.get("detector_image", "color"))
            save_image(outputs.path("detector.png"), picture, cmin=0.0, cmax=1.0)
            written["detector"] = "detector.png"
            if image_npy:
                import numpy

                with open(outputs.path("detector.npy"), "wb") as stream:
                    numpy.save(stream, image.detach().to("cpu", torch.float64).numpy())
                written["detector_npy"] = "detector.npy"
            stage.figure = (f"{image.shape[1]}x{image.shape[0]} px, total {float(image.sum()):.6g} W, peak {peak:.3g} W/px; "
                            + (f"coloured by wavelength ({', '.join(f'{w:g}' for w in shown['wavelengths_nm'])} nm)"
                               if shown["mode"] == "color" else "grey (intensity)") + f", full scale {scale:.3g} W/px")
    if scene_obj.coherent and result.image is not None:
        with Stage("wave", log, quiet) as stage:
            measured = coherent.figures(scene_obj, result)
            result.stats.update(measured)
            stage.figure = _wave_figure(result.stats, measured)
    found = {}
    if result.image is not None and lenses:
        with Stage("spots", log, quiet) as stage:
            found = spots(scene_obj, result)
            stage.figure = _spot_figure(found)
    if render:
        from . import build
        from . import blender

        with Stage("build", log, quiet) as stage:
            counts = build.build_scene(scene_obj, result, resolution=resolution)
            drawn = build.last_drawn()
            stage.figure = ", ".join(f"{v} {k}" for k, v in counts.items())
            distance = build.drawn_figure(drawn)
            if distance:
                stage.figure += f"; {distance} (drawn triangles from the true surfaces)"
        if blend_only:  # the render farm's job: the settings that `render` would use, saved, and no render
            with Stage("cycles", log, quiet) as stage:
                made = blender.configure_cycles(None, samples=samples, seed=settings.get("seed", 0))
                made.render.filepath = "//render_####"  # frame 1: render_0001.png beside the .blend
                made.render.use_file_extension = True
                made.render.image_settings.file_format = "PNG"
                stage.figure = f"Cycles, {samples} samples, {build.render_size()} px, to //render_####.png (not rendered)"
        else:
            with Stage("render", log, quiet) as stage:
                blender.render(outputs.path("render.png"), samples=samples, seed=settings.get("seed", 0))
                written["render"] = "render.png"
                stage.figure = f"Cycles, {samples} samples, {build.render_size()} px"
        interrupts.check()  # a Ctrl-C during the render (which Blender reports and drops)
        with Stage("save", log, quiet) as stage:
            blender.save_blend(outputs.path("scene.blend"))
            written["blend"] = "scene.blend"
            stage.figure = outputs.final("scene.blend")
    written["summary"] = "summary.json"
    finals = {key: outputs.final(name) for key, name in written.items()}
    summary = {"scene": scene_obj.name, "file": path, "stats": result.stats, "lenses": lenses,
               "spots": found, "detector": shown if result.image is not None else None, "stages": log, "outputs": finals}
    if drawn is not None:  # rendered: what each element became in Blender
        summary["drawn"] = drawn
    write_atomic(outputs.path("summary.json"), json.dumps(summary, indent=2).encode())
    return summary, set(written.values())
