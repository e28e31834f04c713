"""End to end over real UDP with MAVProxy, headless: connects, shows the PX4 mode, downloads the
parameters, switches mode and arms; lists, puts and gets files by MAVLink FTP.

MAVProxy's param module first asks for ArduPilot's @PARAM/param.pck by FTP: the vehicle, as PX4,
has no such file (FileNotFound), and MAVProxy falls back to PARAM_REQUEST_LIST at once."""

import queue
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from firmware_sim.params import PARAM_SPECS

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
PARAMETERS_WITHIN_S = 10.0


class Console:
    """MAVProxy's stdin and stdout, line by line."""

    def __init__(self, proc):
        self.proc = proc
        self.lines = queue.Queue()
        self.seen = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @classmethod
    def start(cls, port: int, cwd) -> "Console":
        """Headless MAVProxy listening for the vehicle's GCS link on `port`, run in `cwd`."""
        return cls(subprocess.Popen([sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}",
                                     "--no-state"],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True, cwd=cwd))

    def close(self):
        """After the process ended: the reader has met end of file; close the pipes."""
        self._reader.join(timeout=10)
        self.proc.stdout.close()
        if not self.proc.stdin.closed:
            self.proc.stdin.close()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def expect(self, text, timeout_s=30.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                continue
            self.seen.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy never printed {text!r}; it printed:\n" + "\n".join(self.seen[-40:]))

    def send(self, command):
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()


@contextmanager
def mavproxy_on(sim, cwd):
    """MAVProxy (a Console) on the GCS link of `sim` (conftest's SimProcess) for the with-block;
    then end of input, on which MAVProxy quits, and Ctrl-C to the vehicle, which must exit cleanly."""
    console = Console.start(sim.gcs_remote, cwd)
    try:
        yield console
        console.proc.stdin.close()
        console.proc.wait(timeout=30)
    finally:
        if console.proc.poll() is None:
            console.proc.kill()
        console.proc.wait()
        console.close()
        code, out = sim.stop()
    assert code == 0, out


def test_mavproxy_connects_downloads_parameters_and_arms(tiltquad_sim, tmp_path):
    sim = tiltquad_sim("--status-interval", "0")
    with mavproxy_on(sim, tmp_path) as console:
        console.expect("Detected vehicle 1:1")
        console.expect("Mode LOITER")                               # PX4's Hold, decoded by MAVProxy
        console.expect(f"Received {len(PARAM_SPECS)} parameters", timeout_s=PARAMETERS_WITHIN_S)
        console.send("param show MIS_TAKEOFF_ALT")
        assert console.expect("MIS_TAKEOFF_ALT").split()[-1] == "2.5"
        console.send("param show PWM_MAIN_MAX1")                    # an integer, PX4-encoded
        assert console.expect("PWM_MAIN_MAX1").split()[-1] == "2000"
        console.send("param set CTL_KP1 8")
        for _ in range(10):                                         # the set is acknowledged asynchronously
            console.send("param fetch CTL_KP1")
            if float(console.expect("CTL_KP1 = ").split()[-1]) == 8.0:
                break
        else:
            raise AssertionError("CTL_KP1 did not change")
        # MAVProxy 1.8's `mode NAME` passes PX4's mode tuple where a number belongs and fails before
        # sending anything; its raw command sender works: DO_SET_MODE, custom, AUTO.RTL (POSCTL would
        # need manual control, which MAVProxy does not send). RTL may not arm, as on PX4; Hold may.
        console.send("long DO_SET_MODE 1 4 5")
        console.expect("Mode RTL")
        console.send("arm throttle")
        console.expect("Arming denied: Mode not suitable for arming")
        console.send("long DO_SET_MODE 1 4 3")
        console.expect("Mode LOITER")
        console.send("arm throttle")
        console.expect("COMPONENT_ARM_DISARM: ACCEPTED")
        console.expect("ARMED")


def test_mavproxy_lists_puts_and_gets_the_vehicles_files(tiltquad_sim, tmp_path):
    root = tmp_path / "rootfs"
    root.mkdir()
    (root / "hello.txt").write_text("hello vehicle\n")
    plan = tmp_path / "plan.txt"
    plan.write_bytes(bytes(range(256)) * 20)
    sim = tiltquad_sim("--status-interval", "0", "--ftp-root", str(root))
    with mavproxy_on(sim, tmp_path) as console:
        console.expect(f"Received {len(PARAM_SPECS)} parameters", timeout_s=PARAMETERS_WITHIN_S)
        console.send("ftp list /")
        console.expect("hello.txt\t14")
        console.send(f"ftp put {plan} /plan.txt")
        console.expect("Sent file of length 5120")
        console.send("ftp get /plan.txt back.txt")
        console.expect("Wrote 5120 bytes to back.txt")
    assert (root / "plan.txt").read_bytes() == plan.read_bytes() == (tmp_path / "back.txt").read_bytes()
