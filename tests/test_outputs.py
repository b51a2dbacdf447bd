"""The outputs of `python -m odak_blender render|trace` as one set: Ctrl-C, failures, file modes, bad --out.

Each command runs in a subprocess as a user runs it (see test_cli.py), small: 64x48 px, one sample, 100 rays
per source, except where a long render or trace is wanted so that a Ctrl-C lands in its middle.
"""
import json
import os
import queue
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ("--rays", "100", "--samples", "1", "--resolution", "64x48")
RENDER_SET = ["detector.png", "render.png", "scene.blend", "summary.json"]
RUN_PREFIX = ".odak-blender-run-"


def _child_setup(umask):
    def setup():
        os.umask(umask)
        signal.signal(signal.SIGINT, signal.SIG_DFL)  # as from a terminal, whatever the test runner's parent did
    return setup


def _env():
    return dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))


def cli(*args, umask=0o022, timeout=300):
    return subprocess.run([sys.executable, "-m", "odak_blender", *args], capture_output=True, text=True,
                          timeout=timeout, env=_env(), cwd=ROOT, preexec_fn=_child_setup(umask))


def contents(folder):
    return {name: (folder / name).read_bytes() for name in sorted(os.listdir(folder))}


def mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def interrupt(args, after_line, delay, limit=10.0):
    """Start the command, send SIGINT `delay` s after a stdout line starting with `after_line`; returns
    (exit status, seconds from the signal to the exit, stdout, stderr)."""
    process = subprocess.Popen([sys.executable, "-m", "odak_blender", *args], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT,
                               preexec_fn=_child_setup(0o022))
    lines, errors = queue.Queue(), []
    threading.Thread(target=lambda: [lines.put(line) for line in process.stdout] + [lines.put(None)], daemon=True).start()
    threading.Thread(target=lambda: errors.append(process.stderr.read()), daemon=True).start()
    seen = []
    try:
        deadline = time.monotonic() + 120
        while True:
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            assert line is not None, f"the command ended before {after_line!r}: {''.join(seen)}"
            seen.append(line)
            if line.startswith(after_line):
                break
        time.sleep(delay)
        assert process.poll() is None, "the command had ended before the signal"
        sent = time.monotonic()
        process.send_signal(signal.SIGINT)
        try:
            status = process.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running {limit} s after SIGINT")
        elapsed = time.monotonic() - sent
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    time.sleep(0.1)
    while True:
        line = lines.get(timeout=5)
        if line is None:
            break
        seen.append(line)
    return status, elapsed, "".join(seen), "".join(errors)


@pytest.fixture(scope="module")
def earlier(tmp_path_factory):
    """A complete render set made under umask 077 (every file 0600), as a first run leaves it."""
    out = tmp_path_factory.mktemp("earlier") / "out"
    done = cli("render", "--out", str(out), *SMALL, umask=0o077)
    assert done.returncode == 0, done.stderr
    return out


def copy_of(earlier, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    return out


def test_ctrl_c_during_the_render_exits_130_at_once_and_keeps_the_earlier_outputs(earlier, tmp_path):
    out = copy_of(earlier, tmp_path)
    before = contents(out)
    assert sorted(before) == RENDER_SET
    # 100,000 samples: Cycles would render for many minutes; the signal comes a second into the render.
    status, elapsed, stdout, stderr = interrupt(
        ["render", "--out", str(out), "--rays", "100", "--samples", "100000", "--resolution", "64x48"], "build", 1.0)
    assert status == 130, (stdout, stderr)
    assert elapsed < 3.0, elapsed
    assert "interrupted" in stderr and "Traceback" not in stderr and "CYCLES.render" not in stderr
    assert "\nrender " not in stdout and "summary.json" not in stdout  # neither the render nor the set completed
    assert contents(out) == before  # byte for byte, the earlier detector.png included; no temporary folder left
    print(f"render: SIGINT to exit {elapsed:.3f} s")


def test_ctrl_c_during_the_trace_exits_130_and_keeps_the_earlier_outputs(earlier, tmp_path):
    out = copy_of(earlier, tmp_path)
    before = contents(out)
    # Two million rays per source: a trace of many seconds, interrupted a fraction of a second in.
    status, elapsed, stdout, stderr = interrupt(["trace", "--out", str(out), "--rays", "2000000"], "load", 0.3)
    assert status == 130, (stdout, stderr)
    assert elapsed < 3.0, elapsed
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert "\ntrace " not in stdout
    assert contents(out) == before
    print(f"trace: SIGINT to exit {elapsed:.3f} s")


def test_file_modes_follow_the_umask(earlier, tmp_path):
    # Under umask 077 (the earlier set): every file 0600, the ones the core writes and the ones Blender writes.
    assert {name: mode(earlier / name) for name in RENDER_SET} == dict.fromkeys(RENDER_SET, 0o600)
    # Under umask 022: 0644, for a new set and for one replacing the 0600 files.
    for out in (tmp_path / "new", copy_of(earlier, tmp_path)):
        done = cli("render", "--out", str(out), *SMALL, umask=0o022)
        assert done.returncode == 0, done.stderr
        assert {name: mode(out / name) for name in sorted(os.listdir(out))} == dict.fromkeys(RENDER_SET, 0o644)
    # The writers themselves, in this process: write_atomic (detector.png and summary.json go through it)
    # and the add-on zip.
    from core.tools import default_file_mode, write_atomic
    from odak_blender import addon_build

    old = os.umask(0o027)
    try:
        for umask, expected in ((0o022, 0o644), (0o077, 0o600), (0o002, 0o664)):
            os.umask(umask)
            assert default_file_mode() == expected
            write_atomic(tmp_path / f"file-{umask:o}.txt", b"text")
            zipped = addon_build._write_zip(tmp_path / f"addon-{umask:o}.zip", [("a.txt", b"text")])
            assert mode(tmp_path / f"file-{umask:o}.txt") == expected and mode(zipped) == expected, oct(umask)
    finally:
        os.umask(old)


def _unwritable(folder):
    """Make `folder` unwritable for this user; returns the undo, or None where that cannot be done (root
    without chattr)."""
    if os.geteuid() != 0:
        os.chmod(folder, 0o555)
        return lambda: os.chmod(folder, 0o755)
    if shutil.which("chattr") and subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0:
        return lambda: subprocess.run(["chattr", "-i", str(folder)], check=True)
    return None


def test_bad_outputs_are_refused_before_any_work(tmp_path):
    a_file = tmp_path / "a file"
    a_file.write_bytes(b"keep me")
    clash = tmp_path / "clash"
    (clash / "summary.json").mkdir(parents=True)
    render_clash = tmp_path / "render clash"
    (render_clash / "render.png").mkdir(parents=True)
    locked = tmp_path / "locked"
    locked.mkdir()
    cases = [
        (("trace", "--out", str(a_file)), [f"--out {a_file}", "expected a folder", "found a file"]),
        (("trace", "--out", str(a_file / "sub")), [f"--out {a_file / 'sub'}", f"{a_file} is a file"]),
        (("trace", "--out", str(clash)), [str(clash / "summary.json"), "expected a file", "found a folder"]),
        (("render", "--out", str(render_clash), *SMALL), [str(render_clash / "render.png"), "found a folder"]),
    ]
    undo = _unwritable(locked)
    if undo is not None:
        cases += [
            (("trace", "--out", str(locked)), [f"--out {locked}", "write into", "without write permission"]),
            (("trace", "--out", str(locked / "new")), [f"--out {locked / 'new'}", f"cannot write into {locked}"]),
        ]
    try:
        for args, fragments in cases:
            done = cli(*args)
            assert done.returncode == 1, (args, done.stdout, done.stderr)
            assert done.stderr.startswith("error: ") and "Traceback" not in done.stderr, done.stderr
            for fragment in fragments:
                assert fragment in done.stderr, (fragment, done.stderr)
            assert done.stdout == ""  # no stage ran: no load, no trace
    finally:
        if undo is not None:
            undo()
    assert a_file.read_bytes() == b"keep me"
    assert os.listdir(clash) == ["summary.json"] and os.listdir(clash / "summary.json") == []
    assert os.listdir(render_clash) == ["render.png"] and os.listdir(locked) == []
    if undo is None:
        pytest.skip("running as root without chattr: the unwritable-folder cases were left out")


def test_a_folder_that_refuses_files_and_a_missing_scene_leave_nothing_behind(tmp_path, monkeypatch):
    from odak_blender import pipeline

    # os.access can say yes where creating a file fails (a read-only mount, an ACL): the real mkdtemp decides.
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    out = tmp_path / "new" / "out"
    with monkeypatch.context() as patch:
        patch.setattr(pipeline.tempfile, "mkdtemp", refuse)
        with pytest.raises(pipeline.OutputError, match=r"--out .*out: expected a folder this user can write into, "
                                                        r"could not create a file in it: Permission denied"):
            pipeline.run(out=str(out), render=False, rays=100, quiet=True)
    assert os.listdir(tmp_path) == []  # the folders it had made for --out are gone again
    # A scene error after the folder was made: the folder goes again too.
    done = cli("trace", str(tmp_path / "missing.toml"), "--out", str(out))
    assert done.returncode == 1 and "missing.toml" in done.stderr
    assert os.listdir(tmp_path) == []


def test_a_failed_run_leaves_the_earlier_set_and_a_failed_move_is_undone(tmp_path, monkeypatch):
    from odak_blender import pipeline

    out = tmp_path / "out"
    first = pipeline.run(out=str(out), render=False, rays=100, quiet=True)
    before = contents(out)
    assert sorted(before) == ["detector.png", "summary.json"] and first["outputs"]["summary"] == str(out / "summary.json")
    # The summary fails to write, after the new detector image was made: the old detector image stays.
    def full(*args):
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(pipeline, "write_atomic", full)
        with pytest.raises(OSError, match="No space left"):
            pipeline.run(out=str(out), render=False, rays=300, quiet=True)
    assert contents(out) == before
    # The last move of the set fails (summary.json): the detector image already moved in is put back.
    real_replace, moved = os.replace, []

    def replace(source, target, **kwargs):
        if os.fspath(target) == str(out / "summary.json") and RUN_PREFIX in os.fspath(source):
            raise OSError(5, "Input/output error")
        moved.append(os.fspath(target))
        return real_replace(source, target, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(os, "replace", replace)
        with pytest.raises(OSError, match="Input/output error"):
            pipeline.run(out=str(out), render=False, rays=300, quiet=True)
    assert str(out / "detector.png") in moved  # it had been replaced, then restored
    assert contents(out) == before
    # The same run without the fault: a new set (300 rays per source now) and nothing else in the folder.
    pipeline.run(out=str(out), render=False, rays=300, quiet=True)
    assert sorted(os.listdir(out)) == ["detector.png", "summary.json"]
    assert json.loads((out / "summary.json").read_bytes())["stats"]["rays"] == 900
    assert (out / "detector.png").read_bytes() != before["detector.png"]


def test_a_scene_without_a_detector_removes_the_earlier_detector_image(tmp_path):
    from odak_blender import pipeline

    text = open(pipeline.builtin_scenes()["default"]).read()
    start = text.index("[detector]")
    scene = tmp_path / "no detector.toml"
    scene.write_text(text[:start] + text[text.index("[camera]"):])
    out = tmp_path / "out"
    assert cli("trace", "--out", str(out), "--rays", "100").returncode == 0
    done = cli("trace", str(scene), "--out", str(out), "--rays", "100")
    assert done.returncode == 0, done.stderr
    assert os.listdir(out) == ["summary.json"]  # no detector image of another scene beside the new summary
    assert json.loads((out / "summary.json").read_bytes())["outputs"] == {"summary": str(out / "summary.json")}


def test_run_folders_left_by_killed_runs_are_removed(tmp_path):
    from odak_blender import pipeline

    out = tmp_path / "out"
    out.mkdir()
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a process id no process has now: its run was killed
    host = pipeline._host()
    dead = out / f"{RUN_PREFIX}{gone.pid}-{host}-abcd1234"
    old = out / f"{RUN_PREFIX}{os.getpid()}-elsewhere-abcd1234"  # a live id, but a day and more old
    live = out / f"{RUN_PREFIX}{os.getpid()}-{host}-abcd1234"  # a run under way (this process)
    other = out / ".odak-blender-notes"  # not a run folder
    for folder in (dead, old, live, other):
        folder.mkdir()
        (folder / "detector.png").write_bytes(b"half")
    two_days_ago = time.time() - 2 * 24 * 3600
    os.utime(old, (two_days_ago, two_days_ago))
    done = cli("trace", "--out", str(out), "--rays", "100")
    assert done.returncode == 0, done.stderr
    assert sorted(os.listdir(out)) == sorted([live.name, other.name, "detector.png", "summary.json"])


def test_python_callers_get_keyboard_interrupt_and_their_signal_setup_back(tmp_path):
    """run() from Python (not the command line): a SIGINT raises KeyboardInterrupt, nothing is replaced,
    and the wakeup fd and the SIGINT handler are the caller's again."""
    from odak_blender import pipeline

    # A caller with Python's own SIGINT handler (an earlier test or library in this process may have
    # left another one; that case, where run() leaves SIGINT to the caller, has its own tests).
    found = signal.signal(signal.SIGINT, signal.default_int_handler)
    out = tmp_path / "out"
    pipeline.run(out=str(out), render=False, rays=100, quiet=True)
    before = contents(out)
    mine_r, mine_w = socket.socketpair()
    mine_w.setblocking(False)
    previous = signal.set_wakeup_fd(mine_w.fileno())
    try:
        timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
        timer.start()
        with pytest.raises(KeyboardInterrupt):  # 8 M rays: seconds of work, far past the signal at 0.5 s
            pipeline.run(out=str(out), render=False, rays=8_000_000, quiet=True)
        timer.join()
        assert signal.set_wakeup_fd(mine_w.fileno()) == mine_w.fileno()  # ours again
        mine_r.settimeout(2.0)
        assert int(signal.SIGINT) in mine_r.recv(16)  # and it saw the signal that came during the run
    finally:
        signal.set_wakeup_fd(previous)
        mine_r.close()
        mine_w.close()
        handler = signal.signal(signal.SIGINT, found)
    assert handler is signal.default_int_handler
    assert [t for t in threading.enumerate() if t.name == "odak-blender interrupts"] == []
    assert contents(out) == before
