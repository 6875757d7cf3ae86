"""Re-publishes the simulator's IMU on a ROS 2 topic with Eclipse Cyclone DDS (the `cyclonedds` package): the
publisher tests/tests/ros2.rs feeds `ratectl run --imu ros2:///…` from.

    python3 relay.py --imu-tcp HOST:PORT --domain D --topic /imu --rate-hz 1000 --log OUT.jsonl [fault…]

It reads the simulator's SPI-bridge frames (docs/src/formats/protocols.md: 35-byte frames, big-endian, CRC-16/
CCITT-FALSE), and publishes each sample as sensor_msgs/msg/Imu in REP 103/145 units (rad/s, m/s²), stamped
with its counter's time. Each published message goes to OUT.jsonl as it was sent: stamp, rates, accelerations.

Faults, for the bad-input tests: --wrong-type (std_msgs/msg/Float64 on the topic instead), --stop-after N
(the publisher goes away after N messages), --swap-every K (each K-th message swapped with the next: stamps
that go back), --nan-every K (each K-th message's angular_velocity.x is NaN).
"""
import argparse
import binascii
import math
import socket
import struct
import sys
import time
from dataclasses import dataclass

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.topic import Topic


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Imu(IdlStruct, typename="sensor_msgs::msg::dds_::Imu_"):
    header: Header
    orientation: Quaternion
    orientation_covariance: array[float64, 9]
    angular_velocity: Vector3
    angular_velocity_covariance: array[float64, 9]
    linear_acceleration: Vector3
    linear_acceleration_covariance: array[float64, 9]


@dataclass
class Float64(IdlStruct, typename="std_msgs::msg::dds_::Float64_"):
    data: float64


GYRO_LSB_DPS = 0.025 / 65536.0
ACCEL_LSB_G = 0.25e-3 / 65536.0
G = 9.80665
# The stamps start at a time of day, so that sec and nanosec both carry.
EPOCH_NS = 1_766_620_800_000_000_000


def frames(sock):
    """The simulator's samples: (counter unwrapped, gyro deg/s, accel g)."""
    buf = b""
    last = None
    unwrapped = 0
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            return
        buf += chunk
        while True:
            i = buf.find(b"\xa5\x5a")
            if i < 0 or len(buf) - i < 35:
                buf = buf[i:] if i >= 0 else buf[-1:]
                break
            f = buf[i : i + 35]
            if f[2] != 30 or binascii.crc_hqx(f[2:33], 0xFFFF) != struct.unpack(">H", f[33:35])[0]:
                buf = buf[i + 1 :]
                continue
            buf = buf[i + 35 :]
            g = struct.unpack(">3i", f[5:17])
            a = struct.unpack(">3i", f[17:29])
            c = struct.unpack(">H", f[31:33])[0]
            unwrapped += 0 if last is None else (c - last) & 0xFFFF
            last = c
            yield unwrapped, [v * GYRO_LSB_DPS for v in g], [v * ACCEL_LSB_G for v in a]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--imu-tcp", required=True)
    p.add_argument("--domain", type=int, required=True)
    p.add_argument("--topic", default="/imu")
    p.add_argument("--rate-hz", type=float, required=True)
    p.add_argument("--log", required=True)
    p.add_argument("--wrong-type", action="store_true")
    p.add_argument("--stop-after", type=int)
    p.add_argument("--swap-every", type=int)
    p.add_argument("--nan-every", type=int)
    args = p.parse_args()

    dp = DomainParticipant(args.domain)
    qos = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(100))
    if args.wrong_type:
        w = DataWriter(dp, Topic(dp, "rt" + args.topic, Float64), qos=qos)
        while True:
            w.write(Float64(1.0))
            time.sleep(0.01)
    w = DataWriter(dp, Topic(dp, "rt" + args.topic, Imu), qos=qos)
    host, port = args.imu_tcp.rsplit(":", 1)
    sock = socket.create_connection((host, int(port)))
    log = open(args.log, "w", buffering=1 << 20)
    z9 = [0.0] * 9
    held = None
    n = 0
    for counter, g_dps, a_g in frames(sock):
        t = EPOCH_NS + round(counter * 1e9 / args.rate_hz)
        w_rad = [math.radians(v) for v in g_dps]
        a_mps2 = [v * G for v in a_g]
        n += 1
        if args.nan_every and n % args.nan_every == 0:
            w_rad[0] = float("nan")
        msg = Imu(
            Header(Time(t // 1_000_000_000, t % 1_000_000_000), "imu"),
            Quaternion(0.0, 0.0, 0.0, 0.0),
            [-1.0] + [0.0] * 8,
            Vector3(*w_rad),
            z9,
            Vector3(*a_mps2),
            z9,
        )
        out = [msg]
        if args.swap_every:
            if held is not None:
                out = [msg, held]
                held = None
            elif n % args.swap_every == 0:
                held, out = msg, []
        for m in out:
            w.write(m)
            s = m.header.stamp
            v, f = m.angular_velocity, m.linear_acceleration
            # repr() writes the shortest text that reads back as the same double (NaN as NaN, which the
            # test's JSON reader takes).
            log.write(f'{{"sec":{s.sec},"nanosec":{s.nanosec},"w":[{v.x!r},{v.y!r},{v.z!r}],"a":[{f.x!r},{f.y!r},{f.z!r}]}}\n')
        if args.stop_after and n >= args.stop_after:
            log.close()
            return


if __name__ == "__main__":
    main()
