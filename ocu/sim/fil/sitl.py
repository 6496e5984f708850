"""Sans-I/O codec of the socket protocol between the simulator and the SITL firmware.

All of it is in spec/fil.md ("Transport", "Simulator -> firmware", "Firmware ->
simulator"), read from the CrazySim fork of crazyflie-firmware (``socketlink.c``,
``sensors_sitl.c``, ``power_distribution_sitl.c``, ``crtp_localization_service.c``):

- One UDP datagram is one CRTP packet: the header byte, then the payload.
- Handshake: ``cf2`` sends the single byte 0xF3 until the simulator answers 0xF3.
- Simulator -> firmware, CRTP port 9 (header 0x90): IMU (type 0; int16 acc in
  g * 65536/32, int16 gyro in deg/s * 65536/4000, body frame) and baro (type 2;
  float pressure in mbar, temperature in C, height above sea level in m).
- Simulator -> firmware, CRTP localization port 6 channel 1 (header 0x61): the
  external pose (id 8, float x y z qx qy qz qw).
- Firmware -> simulator, port 9: 9 bytes of motor PWM (uint16 m1..m4), and once,
  after the gyro bias is found, 2 bytes with data[0] = 1 (calibration done).
  Everything else the firmware sends is ordinary CRTP for the radio client.

All multi-byte fields are little-endian (the firmware casts packed structs on
x86-64). The header bytes are written exactly as the firmware's
``CRTP_HEADER(port, channel)`` makes them, with bits 3-2 clear; cflib sets those
bits (ocu.crtp_udp), the firmware ignores them, so ``decode_crtp`` is used to read
a header and these constants to write one.

Nothing here does I/O; ocu.sim.fil.bridge is the shell around it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from ocu.crtp_udp import CrtpDecodeError, decode_crtp

# -- bytes on the wire

HANDSHAKE = b"\xf3"

SIM_PORT = 0x09  # CRTP_PORT_SETPOINT_SIM
SIM_HEADER = SIM_PORT << 4  # 0x90: channel 0, bits 3-2 clear, as CRTP_HEADER writes it
LOCALIZATION_PORT = 0x06
GENERIC_LOCALIZATION_CHANNEL = 1
EXT_POSE_HEADER = LOCALIZATION_PORT << 4 | GENERIC_LOCALIZATION_CHANNEL  # 0x61
EXT_POSE_ID = 8  # EXT_POSE in crtp_localization_service.h

IMU_TYPE = 0  # SENSOR_GYRO_ACC_SIM
MAG_TYPE = 1  # SENSOR_MAG_SIM (not simulated)
BARO_TYPE = 2  # SENSOR_BARO_SIM

# Scale factors of sensors_sitl.c: +-16 g and +-2000 deg/s over the int16 range.
ACC_LSB_PER_G = 65536.0 / 32.0  # 2048 LSB/g
GYRO_LSB_PER_DPS = 65536.0 / 4000.0  # 16.384 LSB/(deg/s)

INT16_MIN = -32768
INT16_MAX = 32767

_IMU = struct.Struct("<BB6h")  # header, type, acc xyz, gyro xyz: 14 bytes
_BARO = struct.Struct("<BB3f")  # header, type, pressure, temperature, asl: 14 bytes
_EXT_POSE = struct.Struct("<BB7f")  # header, id, x y z qx qy qz qw: 30 bytes
_MOTORS = struct.Struct("<B4H")  # header, m1..m4: 9 bytes
_CALIBRATED_LEN = 2  # header, data[0] = 1

# -- the standard atmosphere (the baro's pressure from its height)

SEA_LEVEL_PRESSURE_MBAR = 1013.25
SEA_LEVEL_TEMPERATURE_C = 15.0
_LAPSE_K_PER_M = 0.0065
_SEA_LEVEL_K = 288.15
# g M / (R L) of the ISA troposphere: 9.80665 * 0.0289644 / (8.31447 * 0.0065)
_BARO_EXPONENT = 5.25588


class SitlDecodeError(ValueError):
    """A datagram that breaks the SITL protocol (the peer's fault, not ours)."""


def saturate_int16(value: float) -> int:
    """The nearest int16, clamped at the ends of the range (a sensor saturates, it
    does not wrap). NaN is refused: it would otherwise become an arbitrary reading."""
    if math.isnan(value):
        raise ValueError("a sensor reading cannot be NaN")
    if value >= INT16_MAX:
        return INT16_MAX
    if value <= INT16_MIN:
        return INT16_MIN
    return round(value)


# -- simulator -> firmware


def encode_imu(acc_g: tuple[float, float, float], gyro_dps: tuple[float, float, float]) -> bytes:
    """The IMU packet: specific force in g and angular rate in deg/s, body frame
    (x forward, y left, z up); out-of-range values saturate like the real sensor."""
    ax, ay, az = acc_g
    gx, gy, gz = gyro_dps
    return _IMU.pack(
        SIM_HEADER,
        IMU_TYPE,
        saturate_int16(ax * ACC_LSB_PER_G),
        saturate_int16(ay * ACC_LSB_PER_G),
        saturate_int16(az * ACC_LSB_PER_G),
        saturate_int16(gx * GYRO_LSB_PER_DPS),
        saturate_int16(gy * GYRO_LSB_PER_DPS),
        saturate_int16(gz * GYRO_LSB_PER_DPS),
    )


def pressure_at_height(asl_m: float) -> float:
    """Static pressure (mbar) at a height above sea level, ISA troposphere."""
    return SEA_LEVEL_PRESSURE_MBAR * (1.0 - _LAPSE_K_PER_M * asl_m / _SEA_LEVEL_K) ** _BARO_EXPONENT


def temperature_at_height(asl_m: float) -> float:
    """ISA temperature (C) at a height above sea level."""
    return SEA_LEVEL_TEMPERATURE_C - _LAPSE_K_PER_M * asl_m


def encode_baro(pressure_mbar: float, temperature_c: float, asl_m: float) -> bytes:
    """The baro packet, fields as given."""
    return _BARO.pack(SIM_HEADER, BARO_TYPE, pressure_mbar, temperature_c, asl_m)


def encode_baro_at_height(asl_m: float) -> bytes:
    """The baro packet of an ideal barometer at this height (standard atmosphere)."""
    return encode_baro(pressure_at_height(asl_m), temperature_at_height(asl_m), asl_m)


def encode_ext_pose(
    position: tuple[float, float, float], quaternion_xyzw: tuple[float, float, float, float]
) -> bytes:
    """The external pose (a motion-capture fix): world position in m and the
    body-to-world attitude quaternion, in the firmware's x, y, z, w order."""
    x, y, z = position
    qx, qy, qz, qw = quaternion_xyzw
    return _EXT_POSE.pack(EXT_POSE_HEADER, EXT_POSE_ID, x, y, z, qx, qy, qz, qw)


@dataclass(frozen=True)
class ImuReading:
    acc_lsb: tuple[int, int, int]
    gyro_lsb: tuple[int, int, int]

    @property
    def acc_g(self) -> tuple[float, float, float]:
        ax, ay, az = self.acc_lsb
        return ax / ACC_LSB_PER_G, ay / ACC_LSB_PER_G, az / ACC_LSB_PER_G

    @property
    def gyro_dps(self) -> tuple[float, float, float]:
        gx, gy, gz = self.gyro_lsb
        return gx / GYRO_LSB_PER_DPS, gy / GYRO_LSB_PER_DPS, gz / GYRO_LSB_PER_DPS


@dataclass(frozen=True)
class BaroReading:
    pressure_mbar: float
    temperature_c: float
    asl_m: float


@dataclass(frozen=True)
class ExtPose:
    position: tuple[float, float, float]
    quaternion_xyzw: tuple[float, float, float, float]


def _expect(datagram: bytes, length: int, header: int, what: str) -> None:
    if len(datagram) != length:
        raise SitlDecodeError(f"{what} packet is {len(datagram)} bytes, expected {length}")
    if datagram[0] & 0xF3 != header:  # bits 3-2 are ignored, as the firmware does
        raise SitlDecodeError(f"{what} packet has header 0x{datagram[0]:02x}")


def decode_imu(datagram: bytes) -> ImuReading:
    """Read back an IMU packet (what the firmware's sensors_sitl.c sees)."""
    _expect(datagram, _IMU.size, SIM_HEADER, "IMU")
    _, kind, ax, ay, az, gx, gy, gz = _IMU.unpack(datagram)
    if kind != IMU_TYPE:
        raise SitlDecodeError(f"IMU packet has type {kind}, expected {IMU_TYPE}")
    return ImuReading((ax, ay, az), (gx, gy, gz))


def decode_baro(datagram: bytes) -> BaroReading:
    _expect(datagram, _BARO.size, SIM_HEADER, "baro")
    _, kind, pressure, temperature, asl = _BARO.unpack(datagram)
    if kind != BARO_TYPE:
        raise SitlDecodeError(f"baro packet has type {kind}, expected {BARO_TYPE}")
    return BaroReading(pressure, temperature, asl)


def decode_ext_pose(datagram: bytes) -> ExtPose:
    _expect(datagram, _EXT_POSE.size, EXT_POSE_HEADER, "external pose")
    _, kind, x, y, z, qx, qy, qz, qw = _EXT_POSE.unpack(datagram)
    if kind != EXT_POSE_ID:
        raise SitlDecodeError(f"external pose packet has id {kind}, expected {EXT_POSE_ID}")
    return ExtPose((x, y, z), (qx, qy, qz, qw))


# -- firmware -> simulator


@dataclass(frozen=True)
class Handshake:
    """cf2's 0xF3: answer it with HANDSHAKE."""


@dataclass(frozen=True)
class MotorPwm:
    """One motor command, PWM 0..65535 for m1..m4."""

    m1: int
    m2: int
    m3: int
    m4: int

    def as_tuple(self) -> tuple[int, int, int, int]:
        return self.m1, self.m2, self.m3, self.m4


@dataclass(frozen=True)
class CalibrationDone:
    """The firmware found its gyro bias; the stabilizer can fly from now on."""


@dataclass(frozen=True)
class Relay:
    """Ordinary CRTP for the radio client, to be passed on unchanged."""

    datagram: bytes
    port: int
    channel: int


FromFirmware = Handshake | MotorPwm | CalibrationDone | Relay


def encode_motors(pwm: tuple[int, int, int, int]) -> bytes:
    """The firmware's motor packet (for tests and fake firmwares)."""
    return _MOTORS.pack(SIM_HEADER, *pwm)


def encode_calibration_done() -> bytes:
    return bytes((SIM_HEADER, 1))


def decode_motors(datagram: bytes) -> MotorPwm:
    _expect(datagram, _MOTORS.size, SIM_HEADER, "motor")
    _, m1, m2, m3, m4 = _MOTORS.unpack(datagram)
    return MotorPwm(m1, m2, m3, m4)


def classify(datagram: bytes) -> FromFirmware:
    """What a datagram from cf2 is. SitlDecodeError for an empty datagram, a CRTP
    payload over 30 bytes, or a port-9 packet that is neither motors nor the
    calibration notice; such a datagram must not be relayed either."""
    if datagram == HANDSHAKE:
        return Handshake()
    try:
        port, channel, payload = decode_crtp(datagram)
    except CrtpDecodeError as exc:
        raise SitlDecodeError(str(exc)) from exc
    if port != SIM_PORT:
        return Relay(bytes(datagram), port, channel)
    if len(datagram) == _MOTORS.size:
        return decode_motors(datagram)
    if len(datagram) == _CALIBRATED_LEN:
        if payload[0] != 1:
            raise SitlDecodeError(f"calibration packet carries {payload[0]}, expected 1")
        return CalibrationDone()
    raise SitlDecodeError(
        f"port-9 packet of {len(datagram)} bytes is neither motors nor calibration"
    )
