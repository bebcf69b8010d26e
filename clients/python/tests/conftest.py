"""A real `slamd serve` for the tests: the binary named by SLAMD_BIN (``cargo test`` sets it;
by hand: ``SLAMD_BIN=target/debug/slamd``), on a free loopback port, over a scratch data
directory; killed at the end."""

import json
import os
import socket
import ssl
import subprocess
import tempfile
import time
import urllib.request

import pytest


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The TLS test material of the repository (tests/data/tls/gen.sh): a private CA, a leaf for
# localhost / 127.0.0.1 signed by it, and another CA that signed nothing here.
TLS_DIR = os.path.join(os.path.dirname(__file__), "..", "..", "..", "tests", "data", "tls")


class Server:
    def __init__(self, *args, tokens=None, tls=False):
        binary = os.environ.get("SLAMD_BIN")
        if not binary:
            pytest.fail("SLAMD_BIN must name the slamd binary (cargo test sets it)")
        self.dir = tempfile.TemporaryDirectory(prefix="slamd-py-")
        self.port = _free_port()
        # Over TLS by a name the test certificate carries.
        self.url = (f"https://localhost:{self.port}" if tls
                    else f"http://127.0.0.1:{self.port}")
        cmd = [binary, "serve", "--addr", f"127.0.0.1:{self.port}",
               "--data-dir", os.path.join(self.dir.name, "data"), *args]
        context = None
        if tls:
            cmd += ["--tls-cert", os.path.join(TLS_DIR, "server.pem"),
                    "--tls-key", os.path.join(TLS_DIR, "server.key")]
            context = ssl.create_default_context(cafile=os.path.join(TLS_DIR, "ca.pem"))
        if tokens is not None:
            path = os.path.join(self.dir.name, "tokens.json")
            with open(path, "w") as f:
                json.dump({"tokens": tokens}, f)
            cmd += ["--tokens", path]
        self.log = open(os.path.join(self.dir.name, "slamd.log"), "wb")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self.log)
        deadline = time.time() + 30
        while True:
            try:
                urllib.request.urlopen(self.url + "/healthz", timeout=1, context=context).read()
                break
            except OSError:
                if self.proc.poll() is not None or time.time() > deadline:
                    self.stop()
                    pytest.fail("slamd did not start:\n" + self.read_log())
                time.sleep(0.05)

    def read_log(self):
        with open(os.path.join(self.dir.name, "slamd.log"), "rb") as f:
            return f.read().decode(errors="replace")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        log = self.read_log()
        self.dir.cleanup()
        assert "panicked" not in log, log


@pytest.fixture(scope="module")
def server():
    s = Server("--durability", "os")
    yield s
    s.stop()


TOKENS = {
    "admin": "py-admin-token-0123456789",
    "write": "py-write-token-0123456789",
    "read": "py-read-token-0123456789ab",
    "other": "py-other-owner-0123456789",
}


@pytest.fixture(scope="module")
def secured():
    s = Server("--durability", "os", tokens=[
        {"token": TOKENS["admin"], "role": "admin", "owner": "ops"},
        {"token": TOKENS["write"], "role": "write", "owner": "lab"},
        {"token": TOKENS["read"], "role": "read", "owner": "lab"},
        {"token": TOKENS["other"], "role": "write", "owner": "elsewhere"},
    ])
    yield s
    s.stop()
