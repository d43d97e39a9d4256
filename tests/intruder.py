"""An intruder on the worker's ports, run as a script by the tests (as another OS user where they can):
    python tests/intruder.py COMMAND_ADDRESS TRACE_ADDRESS KEYS_FOLDER
It tries to read the link's secret key, connects a PULL to the trace port and a DEALER to the command port,
sends load + start + heartbeat + status, and prints what it got as one JSON line."""

import json
import sys

import zmq

cmd, trace, keys = sys.argv[1:4]
out = {}
try:
    with open(keys + "/backend.key_secret") as f:
        f.read()
    out["keys_readable"] = True
except OSError:
    out["keys_readable"] = False
ctx = zmq.Context()
pull = ctx.socket(zmq.PULL)
pull.linger = 0
pull.connect(trace)
dealer = ctx.socket(zmq.DEALER)
dealer.linger = 0
dealer.sndtimeo = 1000
dealer.connect(cmd)
for i, c in enumerate(({"cmd": "load", "scenario": "shift-quality", "clock": "batch", "duration_s": 2.0},
                       {"cmd": "start"}, {"cmd": "heartbeat"}, {"cmd": "status"})):
    try:
        dealer.send(json.dumps({**c, "id": i}).encode())
    except zmq.Again:  # the handshake failed: there is nobody to send to
        pass
out["replies"] = bool(dealer.poll(3000))
out["trace"] = bool(pull.poll(4000))
print(json.dumps(out), flush=True)
