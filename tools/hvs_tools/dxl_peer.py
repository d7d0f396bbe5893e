"""The official ROBOTIS SDK (``dynamixel-sdk``) as the peer of ``hvs plant --serial``: talks to
the emulated XL430 bus over its serial line and checks what a lab checks first. Prints one JSON
object with every result; exits 1 if a check fails (``tests/servo_bus.rs`` runs it).

Usage: python -m hvs_tools.dxl_peer --port /dev/pts/N [--baud 57600] [--ids 1,2,3,4]
"""

import argparse
import json
import sys
import time

import dynamixel_sdk as sdk

MODEL_NUMBER = 0
TORQUE_ENABLE = 64
HARDWARE_ERROR_STATUS = 70
GOAL_POSITION = 116
PRESENT_POSITION = 132
XL430_W250 = 1060
ABSENT_ID = 99


def le32(v):
    return list(int(v).to_bytes(4, "little"))


def signed32(v):
    return v - (1 << 32) if v & 0x80000000 else v


class Checks:
    def __init__(self):
        self.results = {}

    def check(self, name, ok, detail):
        self.results[name] = {"ok": bool(ok), "detail": detail}

    def failed(self):
        return [k for k, v in self.results.items() if not v["ok"]]


def run(port_name, baud, ids):
    port = sdk.PortHandler(port_name)
    ph = sdk.PacketHandler(2.0)
    if not port.openPort() or not port.setBaudRate(baud):
        raise SystemExit(f"{port_name}: cannot open at {baud} baud")
    c = Checks()

    models = {}
    for i in ids:
        model, comm, err = ph.ping(port, i)
        models[i] = [model, ph.getTxRxResult(comm), err]
    c.check("ping", all(m[0] == XL430_W250 and m[2] == 0 for m in models.values()), models)
    _, comm, _ = ph.ping(port, ABSENT_ID)
    c.check("absent id is silent", comm == sdk.COMM_RX_TIMEOUT, ph.getTxRxResult(comm))

    torque = {}
    for i in ids:
        comm, err = ph.write1ByteTxRx(port, i, TORQUE_ENABLE, 1)
        value, comm2, _ = ph.read1ByteTxRx(port, i, TORQUE_ENABLE)
        torque[i] = [ph.getTxRxResult(comm), err, value]
    c.check("torque enable", all(t[0] == "[TxRxResult] Communication success!" and t[1] == 0
                                 and t[2] == 1 for t in torque.values()), torque)

    goal = 2148
    comm, err = ph.write4ByteTxRx(port, ids[0], GOAL_POSITION, goal)
    back, comm2, _ = ph.read4ByteTxRx(port, ids[0], GOAL_POSITION)
    c.check("write and read goal position", comm == sdk.COMM_SUCCESS and err == 0 and back == goal,
            [comm, err, back])

    sw = sdk.GroupSyncWrite(port, ph, GOAL_POSITION, 4)
    goals = {i: 2048 + 60 * (k + 1) for k, i in enumerate(ids)}
    for i in ids:
        sw.addParam(i, le32(goals[i]))
    comm = sw.txPacket()
    c.check("group sync write", comm == sdk.COMM_SUCCESS, ph.getTxRxResult(comm))
    time.sleep(0.5)  # at 57 rev/min a few hundred ticks take well under 0.5 s
    sr = sdk.GroupSyncRead(port, ph, PRESENT_POSITION, 4)
    for i in ids:
        sr.addParam(i)
    comm = sr.txRxPacket()
    present = {i: signed32(sr.getData(i, PRESENT_POSITION, 4))
               for i in ids if sr.isAvailable(i, PRESENT_POSITION, 4)}
    c.check("group sync read", comm == sdk.COMM_SUCCESS and present == goals,
            {"result": ph.getTxRxResult(comm), "present": present, "goals": goals})

    hw = {}
    for i in ids:
        value, comm, err = ph.read1ByteTxRx(port, i, HARDWARE_ERROR_STATUS)
        hw[i] = [value, comm, err]
    c.check("hardware error status", all(h == [0, sdk.COMM_SUCCESS, 0] for h in hw.values()), hw)

    # A WRITE (torque off) with a bad CRC is not executed; the next valid packet still answers.
    victim = ids[1]
    raw = [0xFF, 0xFF, 0xFD, 0x00, victim, 0x06, 0x00, 0x03, TORQUE_ENABLE, 0x00, 0x00]
    crc = ph.updateCRC(0, raw, len(raw))
    raw += [(crc & 0xFF) ^ 0x5A, crc >> 8]
    port.clearPort()
    port.writePort(raw)
    time.sleep(0.05)
    reply = list(port.readPort(64))
    value, comm, err = ph.read1ByteTxRx(port, victim, TORQUE_ENABLE)
    model, comm2, _ = ph.ping(port, victim)
    c.check("bad crc not executed", value == 1 and comm == sdk.COMM_SUCCESS and model == XL430_W250,
            {"torque after": value, "reply to the bad packet": reply, "ping after": model})
    port.closePort()
    return c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", required=True)
    ap.add_argument("--baud", type=int, default=57600)
    ap.add_argument("--ids", default="1,2,3,4")
    a = ap.parse_args()
    c = run(a.port, a.baud, [int(x) for x in a.ids.split(",")])
    print(json.dumps(c.results))
    failed = c.failed()
    if failed:
        print("failed: " + ", ".join(failed), file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
