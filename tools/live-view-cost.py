#!/usr/bin/env python3
"""The live view's cost at 1 kHz, measured like with like in one run of `tpgd --sim`.

Starts tpgd with `[live]` on (decimation 1: every cycle on each finger channel) and alternates
phases of equal length: no client, a client reading every channel (tests/foxglove/client.py
read), and a client subscribed to every channel that never reads (client.py stall). For each
phase it reports tpgd's CPU time (utime + stime of the whole process, /proc/PID/stat), the RT
thread's wake-latency and execution-time p50/p99 between two `stats` copies, overruns, missed
periods and samples the RT side dropped. Medians over the rounds; ratios against "none".

  python3 tools/live-view-cost.py [--tpgd target/release/tpgd] [--phase-s 5] [--rounds 3]

Needs python3 with `websockets` (bash tools/setup.sh) and a built tpgd (cargo build --release
--bin tpgd, or the debug binary with --tpgd target/debug/tpgd).
"""

import argparse
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLIENT = os.path.join(ROOT, "tests", "foxglove", "client.py")
TICK = os.sysconf("SC_CLK_TCK")


def api(sock_path, line):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(20)
    s.connect(sock_path)
    s.sendall((line + "\n").encode())
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = s.recv(1 << 20)
        if not chunk:
            break
        buf += chunk
    s.close()
    return json.loads(buf)


def cpu_s(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def percentile(bins, q):
    n = sum(bins)
    acc = 0
    for i, c in enumerate(bins):
        acc += c
        if acc * 100 >= n * q:
            return i
    return len(bins)


def diff(a, b):
    return [y - x for x, y in zip(a + [0] * (len(b) - len(a)), b)]


def phase(pid, sock_path, secs):
    s0, st0, c0 = api(sock_path, '{"cmd":"stats"}'), api(sock_path, '{"cmd":"status"}'), cpu_s(pid)
    t0 = time.monotonic()
    time.sleep(secs)
    s1, st1, c1 = api(sock_path, '{"cmd":"stats"}'), api(sock_path, '{"cmd":"status"}'), cpu_s(pid)
    dt = time.monotonic() - t0
    w = diff(s0["wake_latency_bins"], s1["wake_latency_bins"])
    e = diff(s0["exec_time_bins"], s1["exec_time_bins"])
    rt0, rt1 = st0["rt"], st1["rt"]
    return {
        "cpu_pct": 100.0 * (c1 - c0) / dt,
        "wake_p50_us": percentile(w, 50),
        "wake_p99_us": percentile(w, 99),
        "exec_p50_us": percentile(e, 50),
        "exec_p99_us": percentile(e, 99),
        "overruns": rt1["overruns"] - rt0["overruns"],
        "missed": rt1["missed_periods"] - rt0["missed_periods"],
        "samples_dropped": rt1["samples_dropped"] - rt0["samples_dropped"],
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tpgd", default=os.path.join(ROOT, "target", "release", "tpgd"))
    p.add_argument("--phase-s", type=float, default=5.0)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    tmp = tempfile.mkdtemp(prefix="tpgd-live-cost-")
    with open(os.path.join(ROOT, "config", "tpgd.toml")) as f:
        text = f.read()
    text = text.replace(
        'parameters (docs/operating.md "Live view"). Default false. restart.\nenabled = false',
        'parameters (docs/operating.md "Live view"). Default false. restart.\nenabled = true',
    ).replace('listen = "127.0.0.1:8765"', 'listen = "127.0.0.1:0"')
    text = text.replace('record_dir = "/var/lib/tpgd/records"', f'record_dir = "{tmp}/rec"')
    cfg = os.path.join(tmp, "tpgd.toml")
    with open(cfg, "w") as f:
        f.write(text)
    sock_path = os.path.join(tmp, "tpgd.sock")
    log = open(os.path.join(tmp, "tpgd.log"), "w+")
    d = subprocess.Popen(
        [args.tpgd, "--sim", "--allow-non-rt", "--config", cfg, "--socket", sock_path],
        stdout=subprocess.DEVNULL,
        stderr=log,
    )
    try:
        url = None
        deadline = time.monotonic() + 30
        while url is None:
            if time.monotonic() > deadline or d.poll() is not None:
                log.seek(0)
                sys.exit("tpgd did not start the live view:\n" + log.read())
            log.seek(0)
            m = re.search(r"live view listening on (ws://\S+)", log.read())
            url = m.group(1) if m else None
            time.sleep(0.1)
        while not os.path.exists(sock_path):
            time.sleep(0.1)
        time.sleep(1.0)
        results = {"none": [], "read": [], "stall": []}
        for _ in range(args.rounds):
            for name in ("none", "read", "stall"):
                client = None
                if name != "none":
                    client = subprocess.Popen(
                        [sys.executable, CLIENT, name, url, "--hold-s", str(args.phase_s + 30)],
                        stdout=subprocess.PIPE,
                    )
                    client.stdout.readline()  # subscribed
                    time.sleep(0.5)
                results[name].append(phase(d.pid, sock_path, args.phase_s))
                if client:
                    client.kill()
                    client.wait()
        print(f"tpgd: {args.tpgd}; {args.rounds} rounds of {args.phase_s} s per phase, medians")
        keys = ["cpu_pct", "wake_p50_us", "wake_p99_us", "exec_p50_us", "exec_p99_us", "overruns", "missed", "samples_dropped"]
        print("phase  " + " ".join(f"{k:>15}" for k in keys))
        med = {n: {k: statistics.median(r[k] for r in rs) for k in keys} for n, rs in results.items()}
        for n in ("none", "read", "stall"):
            print(f"{n:6} " + " ".join(f"{med[n][k]:>15.2f}" for k in keys))
        base = med["none"]["cpu_pct"]
        print(
            f"live view CPU cost, one client reading every channel at 1 kHz: "
            f"{med['read']['cpu_pct'] - base:+.2f} % of one CPU ({med['read']['cpu_pct']:.2f} vs {base:.2f} %)"
        )
        for n in ("read", "stall"):
            r = med["none"]["wake_p99_us"] or 1
            print(f"wake p99 ratio {n}/none: {med[n]['wake_p99_us'] / r:.2f}")
        print(json.dumps({"medians": med, "rounds": results}))
    finally:
        d.terminate()
        d.wait(timeout=20)


if __name__ == "__main__":
    main()
