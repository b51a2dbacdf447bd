"""A peer program (optiland, odak, Mitsuba) in its own interpreter, for the benchmarks that
compare against it in one run: the child script is written to `workdir`, started with the
peer's Python, and answers one JSON order per line on stdin with one JSON line on stdout
(its stderr goes to a log, quoted when the child ends early). `{"do": "quit"}` ends it."""
import json
import os
import subprocess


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
