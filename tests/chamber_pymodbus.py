#!/usr/bin/env python3
"""An independent Modbus client for the simulated chamber: pymodbus, not ratectl's code.

Usage: chamber_pymodbus.py HOST PORT [UNIT]

Works from the default register map as docs/src/hardware/chamber.md documents it, with the
scaling done here by hand: holding register 100 is the process value, 300 the set point and 302 the ramp
rate, each a signed 16-bit word in tenths (of °C, of °C/min); 102 is the alarm word, 2000 run/stop.

Reads the process value and the set point it finds, writes set points (one negative, to check the two's
complement), checks that a set point beyond the chamber's limits is refused with exception 3
(IllegalDataValue), writes a ramp rate, and leaves the set point at 45.0 °C for the caller to read back.
Prints one JSON object; exits 0 when every check passed, 1 (with the reason on stderr) when one failed,
2 when pymodbus is missing or the chamber cannot be reached.
"""

import inspect
import json
import sys

try:
    import pymodbus
    from pymodbus.client import ModbusTcpClient
except ImportError:
    print("pymodbus is missing: pip install pymodbus", file=sys.stderr)
    sys.exit(2)

PV = 100
ALARM = 102
SET_POINT = 300
RAMP = 302
RUN = 2000
TENTHS = 0.1


def to_word(value, scale):
    """Engineering value to a signed 16-bit register word (two's complement)."""
    raw = round(value / scale)
    assert -32768 <= raw <= 32767, raw
    return raw & 0xFFFF


def to_signed(word):
    return word - 0x10000 if word & 0x8000 else word


def main():
    if len(sys.argv) not in (3, 4):
        print(__doc__, file=sys.stderr)
        return 2
    host, port = sys.argv[1], int(sys.argv[2])
    unit = int(sys.argv[3]) if len(sys.argv) == 4 else 1
    # pymodbus renamed `slave=` to `device_id=` in 3.10; accept both.
    params = inspect.signature(ModbusTcpClient.read_holding_registers).parameters
    unit_kw = {"device_id": unit} if "device_id" in params else {"slave": unit}

    client = ModbusTcpClient(host, port=port, timeout=3, retries=1)
    if not client.connect():
        print(f"cannot connect to {host}:{port}", file=sys.stderr)
        return 2
    failures = []

    def check(cond, what):
        if not cond:
            failures.append(what)

    def read(addr):
        rr = client.read_holding_registers(addr, count=1, **unit_kw)
        if rr.isError():
            raise RuntimeError(f"read of holding register {addr} failed: {rr}")
        return rr.registers[0]

    def write(addr, word):
        return client.write_register(addr, word, **unit_kw)

    out = {"pymodbus": pymodbus.__version__}
    out["pv_raw"] = read(PV)
    out["pv_c"] = to_signed(out["pv_raw"]) * TENTHS
    out["set_point_found_c"] = to_signed(read(SET_POINT)) * TENTHS
    out["alarm"] = read(ALARM)
    out["running"] = read(RUN)

    # -40.0 °C is -400 tenths: the word 0x10000 - 400 = 65136.
    w = write(SET_POINT, to_word(-40.0, TENTHS))
    check(not w.isError(), f"write of -40.0 °C refused: {w}")
    out["set_point_neg40_raw"] = read(SET_POINT)
    check(out["set_point_neg40_raw"] == 65136, f"-40.0 °C read back as word {out['set_point_neg40_raw']}")
    out["set_point_neg40_c"] = to_signed(out["set_point_neg40_raw"]) * TENTHS

    # Beyond the chamber's limits (default 180 °C): the controller answers exception 3.
    w = write(SET_POINT, to_word(200.0, TENTHS))
    out["out_of_limits_exception"] = getattr(w, "exception_code", None) if w.isError() else None
    check(out["out_of_limits_exception"] == 3, f"200 °C was not refused with exception 3: {w}")
    check(read(SET_POINT) == 65136, "a refused write changed the set point")

    w = write(RAMP, to_word(5.0, TENTHS))
    check(not w.isError(), f"write of ramp 5.0 °C/min refused: {w}")
    out["ramp_raw"] = read(RAMP)
    check(out["ramp_raw"] == 50, f"ramp 5.0 °C/min read back as word {out['ramp_raw']}")

    w = write(SET_POINT, to_word(45.0, TENTHS))
    check(not w.isError(), f"write of 45.0 °C refused: {w}")
    out["set_point_45_raw"] = read(SET_POINT)
    check(out["set_point_45_raw"] == 450, f"45.0 °C read back as word {out['set_point_45_raw']}")
    client.close()

    print(json.dumps(out))
    for f in failures:
        print(f"FAILED: {f}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
