#!/usr/bin/env python3
"""Escapes the units in doc comments that rustdoc takes for intra-doc links.

slamd's docs write units in brackets, `Largest range [m] > 0`, which rustdoc reads as a link to
an item `m` (`rustdoc::broken_intra_doc_links`, an error under the `RUSTDOCFLAGS=-D warnings`
of .ci/run). This runs `cargo doc --no-deps`, takes each such unresolved link whose text is a
unit (a short word, no path), and writes it as `\\[m\\]`, which renders as `[m]`. Real broken
links (paths) are listed, not touched.

    scripts/escape-doc-units.py                   # every file rustdoc complains about
    scripts/escape-doc-units.py src/replay src/load.rs   # only these files or folders
"""
import json
import os
import re
import subprocess
import sys

UNIT = re.compile(r"^[^\s`:/\[\]()]{1,6}$")


def diagnostics():
    env = dict(os.environ)
    env.pop("RUSTDOCFLAGS", None)
    out = subprocess.run(
        ["cargo", "doc", "--no-deps", "--message-format=json"],
        capture_output=True, text=True, env=env, check=False,
    ).stdout
    for line in out.splitlines():
        try:
            msg = json.loads(line)
        except json.JSONDecodeError:
            continue
        m = msg.get("message") if msg.get("reason") == "compiler-message" else None
        if m and (m.get("code") or {}).get("code") == "rustdoc::broken_intra_doc_links":
            yield m


def main(only):
    edits = {}
    for m in diagnostics():
        span = next((s for s in m["spans"] if s["is_primary"]), None)
        text = re.search(r"unresolved link to `([^`]*)`", m["message"])
        if not span or not text:
            continue
        path = span["file_name"]
        if only and not any(path == o or path.startswith(o.rstrip("/") + "/") for o in only):
            continue
        if UNIT.match(text.group(1)):
            edits.setdefault(path, set()).add((span["byte_start"], span["byte_end"]))
        else:
            print(f"{path}:{span['line_start']}: not a unit, fix by hand: {text.group(1)}")
    for path, spans in sorted(edits.items()):
        data = open(path, "rb").read()
        done = 0
        for start, end in sorted(spans, reverse=True):
            if data[start - 1:start] == b"[" and data[end:end + 1] == b"]" and data[start - 2:start - 1] != b"\\":
                data = data[:start - 1] + b"\\[" + data[start:end] + b"\\]" + data[end + 1:]
                done += 1
        open(path, "wb").write(data)
        print(f"{path}: {done} units escaped")


if __name__ == "__main__":
    main(sys.argv[1:])
