"""The SITL socket protocol codec (spec/fil.md) against hand-computed bytes."""

from __future__ import annotations

import math
import struct

import pytest

from ocu.sim.fil import sitl

pytestmark = pytest.mark.unit


def test_handshake_is_the_single_byte_f3() -> None:
    assert sitl.HANDSHAKE == b"\xf3"
    assert sitl.classify(b"\xf3") == sitl.Handshake()


def test_imu_packet_bytes() -> None:
    # 1 g on z -> 2048 LSB; -0.5 g on x -> -1024; 0.25 g on y -> 512.
    # 10 deg/s -> 163.84 -> 164; -100 deg/s -> -1638.4 -> -1638; 0 -> 0.
    packet = sitl.encode_imu((-0.5, 0.25, 1.0), (10.0, -100.0, 0.0))
    assert packet == bytes(
        [0x90, 0x00, 0x00, 0xFC, 0x00, 0x02, 0x00, 0x08, 0xA4, 0x00, 0x9A, 0xF9, 0x00, 0x00]
    )
    assert len(packet) == 14


def test_imu_scale_factors_are_the_firmware_s() -> None:
    # sensors_sitl.c: (2 * 16) / 65536 g and (2 * 2000) / 65536 deg/s per LSB.
    assert sitl.ACC_LSB_PER_G == 2048.0
    assert abs(sitl.GYRO_LSB_PER_DPS - 16.384) < 1e-12


def test_imu_saturates_instead_of_wrapping() -> None:
    reading = sitl.decode_imu(sitl.encode_imu((20.0, -20.0, 15.99), (3000.0, -3000.0, 1999.0)))
    assert reading.acc_lsb == (32767, -32768, 32748)
    assert reading.gyro_lsb == (32767, -32768, 32752)


def test_imu_refuses_nan() -> None:
    with pytest.raises(ValueError, match="NaN"):
        sitl.encode_imu((math.nan, 0.0, 1.0), (0.0, 0.0, 0.0))


def test_imu_round_trip() -> None:
    reading = sitl.decode_imu(sitl.encode_imu((0.1, -0.2, 0.98), (1.5, -2.5, 45.0)))
    assert reading.acc_g == pytest.approx((0.1, -0.2, 0.98), abs=1 / 2048)
    assert reading.gyro_dps == pytest.approx((1.5, -2.5, 45.0), abs=1 / 16.384)


def test_baro_packet_bytes() -> None:
    packet = sitl.encode_baro(1013.25, 15.0, 0.0)
    assert packet == b"\x90\x02" + struct.pack("<3f", 1013.25, 15.0, 0.0)
    assert packet.hex() == "9002" + "00507d44" + "00007041" + "00000000"


def test_standard_atmosphere() -> None:
    assert sitl.pressure_at_height(0.0) == pytest.approx(1013.25)
    # ISA: 898.76 mbar at 1000 m, 1001.29 mbar at 100 m; 8.5 C at 1000 m.
    assert sitl.pressure_at_height(1000.0) == pytest.approx(898.76, abs=0.05)
    assert sitl.pressure_at_height(100.0) == pytest.approx(1001.29, abs=0.02)
    assert sitl.temperature_at_height(1000.0) == pytest.approx(8.5)
    baro = sitl.decode_baro(sitl.encode_baro_at_height(0.5))
    assert baro.asl_m == pytest.approx(0.5)
    assert baro.pressure_mbar == pytest.approx(1013.25 - 0.5 * 0.1201, abs=1e-3)


def test_external_pose_packet_bytes() -> None:
    packet = sitl.encode_ext_pose((1.0, -2.0, 0.5), (0.0, 0.0, 0.0, 1.0))
    assert packet[:2] == b"\x61\x08"  # localization port 6, channel 1; EXT_POSE
    assert packet[2:].hex() == ("0000803f000000c00000003f0000000000000000000000000000803f")
    assert len(packet) == 30  # the largest CRTP packet there is: header + 29 of 30 bytes
    pose = sitl.decode_ext_pose(packet)
    assert pose.position == (1.0, -2.0, 0.5)
    assert pose.quaternion_xyzw == (0.0, 0.0, 0.0, 1.0)


def test_motor_packet_from_the_firmware() -> None:
    # 0x90, then m1..m4 little-endian: 38800 = 0x9790, 0, 65535, 1000 = 0x03e8.
    datagram = bytes([0x90, 0x90, 0x97, 0x00, 0x00, 0xFF, 0xFF, 0xE8, 0x03])
    assert sitl.classify(datagram) == sitl.MotorPwm(38800, 0, 65535, 1000)
    assert sitl.encode_motors((38800, 0, 65535, 1000)) == datagram


def test_calibration_done_packet() -> None:
    assert sitl.classify(b"\x90\x01") == sitl.CalibrationDone()
    assert sitl.encode_calibration_done() == b"\x90\x01"


def test_ordinary_crtp_is_relayed_unchanged() -> None:
    console = b"\x00hello"  # console port 0
    msg = sitl.classify(console)
    assert msg == sitl.Relay(console, port=0, channel=0)
    app = bytes([0xDE, 1, 2, 3])  # app channel as cflib frames it (port 13, channel 2)
    msg = sitl.classify(app)
    assert isinstance(msg, sitl.Relay)
    assert (msg.port, msg.channel, msg.datagram) == (13, 2, app)


def test_header_bits_3_2_do_not_matter_on_port_9() -> None:
    assert sitl.classify(b"\x9c\x01") == sitl.CalibrationDone()


@pytest.mark.parametrize(
    ("datagram", "message"),
    [
        (b"", "empty"),
        (b"\x00" + bytes(31), "at most 30"),
        (b"\x90", "neither motors nor calibration"),
        (b"\x90\x01\x02", "neither motors nor calibration"),
        (b"\x90\x00", "carries 0"),
        (bytes(10).replace(b"\x00", b"\x90", 1), "neither motors nor calibration"),
    ],
)
def test_malformed_datagrams_raise_a_clear_error(datagram: bytes, message: str) -> None:
    with pytest.raises(sitl.SitlDecodeError, match=message):
        sitl.classify(datagram)


def test_decoders_check_length_header_and_type() -> None:
    with pytest.raises(sitl.SitlDecodeError, match="2 bytes, expected 14"):
        sitl.decode_imu(b"\x90\x00")
    with pytest.raises(sitl.SitlDecodeError, match="type 2"):
        sitl.decode_imu(sitl.encode_baro(1.0, 2.0, 3.0))
    with pytest.raises(sitl.SitlDecodeError, match="header 0x90"):
        sitl.decode_ext_pose(b"\x90" + bytes(29))
    with pytest.raises(sitl.SitlDecodeError, match="id 7"):
        sitl.decode_ext_pose(b"\x61\x07" + bytes(28))
