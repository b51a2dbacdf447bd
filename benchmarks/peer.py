"""A peer program (optiland, odak, Mitsuba) in its own interpreter, for the benchmarks that
compare against it in one run: the child script is written to `workdir`, started with the
peer's Python, and answers one JSON order per line on stdin with one JSON line on stdout
(its stderr goes to a log, quoted when the child ends early). `{"do": "quit"}` ends it.
`rounds`: the cases of such a comparison timed in turn."""
import json
import math
import os
import subprocess
import time


def rounds(cases, repeats, rest, calls=1):
    """Best time of each case (a dict of name -> function returning its own seconds or
    None to be timed here), the cases taken in turn, `calls` calls each per round (one
    after the other), after a warm-up round. Each case starts after a rest of `rest`
    seconds: the worker threads of the case before (torch's OpenMP pool, numpy's or
    drjit's in the peer's process) spin for a while after their last task, and would
    take the cores from the next case. (A CPU that has rested also runs its first tens of
    milliseconds slower: `calls` > 1 times a case once it is going.)"""
    best = {name: math.inf for name in cases}
    for r in range(repeats + 1):
        for name, fn in cases.items():
            time.sleep(rest)
            for _ in range(calls):
                start = time.perf_counter()
                own = fn()
                elapsed = own if own is not None else time.perf_counter() - start
                if r:
                    best[name] = min(best[name], elapsed)
    return best


class Peer:
    def __init__(self, name, python, script, workdir, first, cwd=None):
        """`name` (for messages and file names), `python` (the peer's interpreter), `script`
        (the child's source), `first` (the first order: its answer is `info`)."""
        self.name = name
        self.script = os.path.join(workdir, f"{name.lower()}_child.py")
        with open(self.script, "w") as handle:
            handle.write(script)
        self.log = open(os.path.join(workdir, f"{name.lower()}_child.log"), "w+")
        self.proc = subprocess.Popen([python, "-W", "ignore", self.script], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.log, text=True, bufsize=1, cwd=cwd)
        self.info = self.ask(first)

    def ask(self, order):
        self.proc.stdin.write(json.dumps(order) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            self.log.seek(0)
            raise RuntimeError(f"the {self.name} subprocess ended:\n" + self.log.read()[-3000:])
        return json.loads(line)

    def close(self):
        try:
            self.proc.stdin.write(json.dumps({"do": "quit"}) + "\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=30)
        except (BrokenPipeError, subprocess.TimeoutExpired):
            self.proc.kill()
        self.log.close()
