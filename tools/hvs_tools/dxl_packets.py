"""Instruction packets as the official ROBOTIS SDK (``dynamixel-sdk``) builds them, one JSON line
each (``{"name": ..., "hex": ...}``), for hvs's Protocol 2.0 codec to be compared with
(``tests/dynamixel_codec.rs``). The SDK writes to a port that records the bytes and never answers.

Usage: python -m hvs_tools.dxl_packets
"""

import json

import dynamixel_sdk as sdk

GOAL_POSITION = 116
PRESENT_POSITION = 132


class RecordingPort(sdk.PortHandler):
    """A port that keeps what the SDK writes and has nothing to read."""

    def __init__(self):
        super().__init__("recording")
        self.baudrate = 1_000_000
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        self.written = []

    def openPort(self):
        return True

    def closePort(self):
        pass

    def clearPort(self):
        pass

    def getBytesAvailable(self):
        return 0

    def readPort(self, length):
        return []

    def writePort(self, packet):
        self.written.append(bytes(packet))
        return len(packet)


def le32(v):
    return [sdk.DXL_LOBYTE(sdk.DXL_LOWORD(v)), sdk.DXL_HIBYTE(sdk.DXL_LOWORD(v)),
            sdk.DXL_LOBYTE(sdk.DXL_HIWORD(v)), sdk.DXL_HIBYTE(sdk.DXL_HIWORD(v))]


def packets():
    """(name, bytes) of each case, in order."""
    port = RecordingPort()
    ph = sdk.PacketHandler(2.0)
    out = []

    def take(name):
        out.append((name, port.written[-1]))
        # The *Tx calls leave the port "in use" for the reply they expect; there is none.
        port.is_using = False

    ph.ping(port, 1)
    take("ping-1")
    ph.readTx(port, 3, PRESENT_POSITION, 4)
    take("read-3-present-position")
    ph.writeTxOnly(port, 2, GOAL_POSITION, 4, le32(2100))
    take("write-2-goal-2100")
    ph.writeTxOnly(port, 4, GOAL_POSITION, 4, [0xFF, 0xFF, 0xFD, 0x01])
    take("write-4-ff-ff-fd-as-sent")
    # The SDK's own stuffing of that packet. Its txPacket (4.1.0) drops addStuffing's result
    # when stuffing lengthens the packet, so the packet it sends above is not stuffed.
    stuffed = ph.addStuffing(list(port.written[-1]))
    crc = ph.updateCRC(0, stuffed, len(stuffed) - 2)
    stuffed[-2:] = [sdk.DXL_LOBYTE(crc), sdk.DXL_HIBYTE(crc)]
    out.append(("write-4-ff-ff-fd-stuffed", bytes(stuffed)))
    ph.reboot(port, 4)
    take("reboot-4")
    sw = sdk.GroupSyncWrite(port, ph, GOAL_POSITION, 4)
    for dxl_id, ticks in [(1, 2048), (2, 1995), (3, 2101), (4, 2004)]:
        sw.addParam(dxl_id, le32(ticks))
    sw.txPacket()
    take("sync-write-goal-1234")
    sr = sdk.GroupSyncRead(port, ph, PRESENT_POSITION, 4)
    for dxl_id in [1, 2, 3, 4]:
        sr.addParam(dxl_id)
    sr.txPacket()
    take("sync-read-present-position-1234")
    return out


def main():
    for name, data in packets():
        print(json.dumps({"name": name, "hex": data.hex()}))


if __name__ == "__main__":
    main()
