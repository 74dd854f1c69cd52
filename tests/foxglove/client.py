#!/usr/bin/env python3
"""A Foxglove WebSocket client, independent of the daemon's SDK: only the `websockets` package and
the protocol as published (the foxglove.websocket.v1 specification: JSON ops, binary message
data with opcode 1). The `foxglove` SDK's server negotiates that protocol under the name
`foxglove.sdk.v1` (identical messages; `foxglove.websocket.v1` alone is refused with HTTP 400,
which `subprotocols` shows). Used by tests/live_view.rs, tests/daemon_alloc.rs and
tools/live-view-cost.py.

  subprotocols URL
      which subprotocol names the server accepts: {"foxglove.websocket.v1": ..., ...}

  check URL --finger N --window-s S --set NAME=VALUE --reject NAME=VALUE
      advertise -> subscribe to /tpgd/finger/N -> count samples over S seconds and check each
      against the advertised JSON Schema -> getParameters -> setParameters NAME=VALUE (answered
      with the new value?) -> setParameters of the rejected value (answered with the old value
      and an error status?). Prints one JSON object with what it saw.
  set URL NAME=VALUE
      setParameters of one value; prints the answer and any status messages.
  stall URL --hold-s S
      subscribes to every channel, then stops reading (a tiny receive buffer, no recv calls)
      for S seconds. Prints {"stalled": true} once subscribed.
  read URL --hold-s S
      subscribes to every channel and reads everything for S seconds; prints the counts.
"""

import argparse
import asyncio
import json
import socket
import struct
import sys
import time
from urllib.parse import urlparse

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


def connect(url, subprotocol=SUBPROTOCOL, **kw):
    return websockets.connect(
        url,
        subprotocols=[subprotocol],
        max_size=None,
        open_timeout=20,
        ping_interval=None,
        **kw,
    )


async def handshake(ws):
    """serverInfo and the advertised channels, by topic."""
    info, channels = None, {}
    deadline = time.monotonic() + 20
    while info is None or not channels:
        left = deadline - time.monotonic()
        if left <= 0:
            raise SystemExit(f"no serverInfo/advertise within 20 s (info={info})")
        msg = await asyncio.wait_for(ws.recv(), left)
        if isinstance(msg, bytes):
            continue
        m = json.loads(msg)
        if m.get("op") == "serverInfo":
            info = m
        elif m.get("op") == "advertise":
            for c in m["channels"]:
                channels[c["topic"]] = c
    # Several advertise messages may follow: take what arrives within a short quiet time.
    while True:
        try:
            msg = await asyncio.wait_for(ws.recv(), 0.3)
        except asyncio.TimeoutError:
            break
        if isinstance(msg, str):
            m = json.loads(msg)
            if m.get("op") == "advertise":
                for c in m["channels"]:
                    channels[c["topic"]] = c
    return info, channels


JSON_TYPES = {
    "number": (int, float),
    "integer": (int,),
    "boolean": (bool,),
    "string": (str,),
    "null": (type(None),),
    "object": (dict,),
    "array": (list,),
}


def type_ok(value, spec, defs):
    """A small JSON Schema check: `type` (one or a list), `enum`, `$ref`, `anyOf`/`oneOf`."""
    if "$ref" in spec:
        name = spec["$ref"].split("/")[-1]
        return type_ok(value, defs.get(name, {}), defs)
    for key in ("anyOf", "oneOf"):
        if key in spec:
            return any(type_ok(value, s, defs) for s in spec[key])
    if "enum" in spec and value not in spec["enum"]:
        return False
    if "const" in spec and value != spec["const"]:
        return False
    t = spec.get("type")
    if t is None:
        return True
    types = t if isinstance(t, list) else [t]
    for name in types:
        py = JSON_TYPES[name]
        if isinstance(value, bool) and name in ("number", "integer"):
            continue
        if isinstance(value, py):
            return True
    return False


def schema_errors(msg, schema):
    """What in `msg` disagrees with the object schema `schema` (empty: it conforms)."""
    defs = schema.get("$defs", schema.get("definitions", {}))
    props = schema.get("properties", {})
    errors = []
    for k in schema.get("required", []):
        if k not in msg:
            errors.append(f"missing {k}")
    for k, v in msg.items():
        if k not in props:
            if schema.get("additionalProperties") is False:
                errors.append(f"unexpected {k}")
            continue
        if not type_ok(v, props[k], defs):
            errors.append(f"{k}={v!r} does not match {props[k]}")
    return errors


async def expect_parameter_values(ws, req_id, timeout=30):
    """The parameterValues answer to `req_id`, and any status messages seen meanwhile."""
    statuses = []
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return None, statuses
        msg = await asyncio.wait_for(ws.recv(), left)
        if isinstance(msg, bytes):
            continue
        m = json.loads(msg)
        if m.get("op") == "status":
            statuses.append(m)
        elif m.get("op") == "parameterValues" and m.get("id") == req_id:
            # Give a status sent along with the answer a moment to arrive.
            try:
                while True:
                    more = await asyncio.wait_for(ws.recv(), 0.5)
                    if isinstance(more, str):
                        mm = json.loads(more)
                        if mm.get("op") == "status":
                            statuses.append(mm)
            except asyncio.TimeoutError:
                pass
            return m["parameters"], statuses


def name_value(s):
    name, value = s.split("=", 1)
    return name, float(value)


async def check(args):
    out = {}
    async with connect(args.url) as ws:
        out["subprotocol"] = ws.subprotocol
        info, channels = await handshake(ws)
        out["capabilities"] = info.get("capabilities", [])
        out["topics"] = sorted(channels)
        topic = f"/tpgd/finger/{args.finger}"
        ch = channels[topic]
        out["channel"] = {k: ch[k] for k in ("topic", "encoding", "schemaName", "schemaEncoding")}
        schema = json.loads(ch["schema"])
        out["schema_properties"] = sorted(schema.get("properties", {}))
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
        # Settle: the first messages may be a burst of what was queued.
        t_first = None
        count, cycles, bad, other_sub = 0, [], [], 0
        settle_until = time.monotonic() + 0.5
        window_end = None
        while True:
            now = time.monotonic()
            if window_end is not None and now >= window_end:
                break
            msg = await asyncio.wait_for(ws.recv(), 20)
            if not isinstance(msg, bytes) or msg[0] != OP_MESSAGE_DATA:
                continue
            sub, _log_time = struct.unpack_from("<IQ", msg, 1)
            if sub != 7:
                other_sub += 1
                continue
            body = json.loads(msg[13:])
            now = time.monotonic()
            if now < settle_until:
                continue
            if window_end is None:
                t_first = now
                window_end = now + args.window_s
            count += 1
            cycles.append(body["cycle"])
            errs = schema_errors(body, schema)
            if errs and len(bad) < 5:
                bad.append(errs)
            if body.get("finger") != args.finger and len(bad) < 5:
                bad.append([f"finger {body.get('finger')} on {topic}"])
            last = body
        out["window_s"] = time.monotonic() - t_first
        out["count"] = count
        out["rate_hz"] = count / out["window_s"]
        out["cycle_span"] = cycles[-1] - cycles[0] if cycles else 0
        steps = sorted({b - a for a, b in zip(cycles, cycles[1:])})
        out["cycle_steps"] = steps[:10]
        out["schema_errors"] = bad
        out["other_subscription_messages"] = other_sub
        out["last_message"] = last
        await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [7]}))

        await ws.send(json.dumps({"op": "getParameters", "parameterNames": [], "id": "all"}))
        params, _ = await expect_parameter_values(ws, "all")
        out["parameters"] = {p["name"]: p.get("value") for p in (params or [])}

        name, value = name_value(args.set)
        await ws.send(json.dumps({"op": "setParameters", "parameters": [{"name": name, "value": value}], "id": "set"}))
        params, statuses = await expect_parameter_values(ws, "set")
        out["set_answer"] = params
        out["set_statuses"] = statuses

        if args.reject:
            name, value = name_value(args.reject)
            await ws.send(json.dumps({"op": "setParameters", "parameters": [{"name": name, "value": value}], "id": "reject"}))
            params, statuses = await expect_parameter_values(ws, "reject")
            out["reject_answer"] = params
            out["reject_statuses"] = statuses
    print(json.dumps(out), flush=True)


async def set_one(args):
    """setParameters NAME=VALUE alone: the answer and the status messages."""
    async with connect(args.url) as ws:
        await handshake(ws)
        name, value = name_value(args.param)
        await ws.send(json.dumps({"op": "setParameters", "parameters": [{"name": name, "value": value}], "id": "set"}))
        params, statuses = await expect_parameter_values(ws, "set")
    print(json.dumps({"answer": params, "statuses": statuses}), flush=True)


async def subprotocols(args):
    out = {}
    for name in ("foxglove.websocket.v1", "foxglove.sdk.v1"):
        try:
            async with connect(args.url, subprotocol=name) as ws:
                out[name] = {"accepted": True, "negotiated": ws.subprotocol}
        except Exception as e:  # the handshake's refusal, as the library reports it
            out[name] = {"accepted": False, "error": str(e)}
    print(json.dumps(out), flush=True)


async def subscribe_all(ws, channels):
    subs = [{"id": i + 1, "channelId": c["id"]} for i, c in enumerate(channels.values())]
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


async def stall(args):
    # A tiny receive buffer so the server's socket backs up at once.
    u = urlparse(args.url)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((u.hostname, u.port))
    async with connect(args.url, sock=sock, max_queue=1) as ws:
        _, channels = await handshake(ws)
        await subscribe_all(ws, channels)
        print(json.dumps({"stalled": True, "channels": len(channels)}), flush=True)
        # Never read again: the library stops reading the socket once its queue is full.
        await asyncio.sleep(args.hold_s)


async def read(args):
    counts = {}
    async with connect(args.url) as ws:
        _, channels = await handshake(ws)
        by_sub = {i + 1: c["topic"] for i, c in enumerate(channels.values())}
        await subscribe_all(ws, channels)
        print(json.dumps({"reading": True}), flush=True)
        end = time.monotonic() + args.hold_s
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            try:
                msg = await asyncio.wait_for(ws.recv(), left)
            except asyncio.TimeoutError:
                break
            if isinstance(msg, bytes) and msg[0] == OP_MESSAGE_DATA:
                sub = struct.unpack_from("<I", msg, 1)[0]
                counts[by_sub.get(sub, "?")] = counts.get(by_sub.get(sub, "?"), 0) + 1
    print(json.dumps({"counts": counts}), flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check")
    c.add_argument("url")
    c.add_argument("--finger", type=int, default=0)
    c.add_argument("--window-s", type=float, default=2.0)
    c.add_argument("--set", required=True)
    c.add_argument("--reject")
    for name in ("stall", "read"):
        s = sub.add_parser(name)
        s.add_argument("url")
        s.add_argument("--hold-s", type=float, default=10.0)
    so = sub.add_parser("set")
    so.add_argument("url")
    so.add_argument("param")
    sp = sub.add_parser("subprotocols")
    sp.add_argument("url")
    args = p.parse_args()
    cmds = {"check": check, "stall": stall, "read": read, "set": set_one, "subprotocols": subprotocols}
    asyncio.run(cmds[args.cmd](args))


if __name__ == "__main__":
    sys.exit(main())
