"""MIT-mode frames: golden bytes worked out by hand from the bit layout, round trips, clamping."""

from __future__ import annotations

import math

import pytest

from daisyd.drivers.protocol import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    SET_ZERO_POSITION,
    Frame,
    MitCommand,
    MitProtocol,
    MotorFeedback,
    MotorRanges,
    MotorSpec,
    decode_command,
    decode_reply,
    encode_command,
    encode_reply,
    float_to_uint,
    make_protocol,
    uint_to_float,
)

COMMON = MotorRanges()  # p +-12.5, v +-65, kp 0..500, kd 0..5, t +-18
DAISY = MotorRanges(v_min=-10.0, v_max=10.0, t_min=-24.0, t_max=24.0)


def test_special_frames_are_the_documented_bytes() -> None:
    assert ENTER_MOTOR_MODE.hex() == "fffffffffffffffc"
    assert EXIT_MOTOR_MODE.hex() == "fffffffffffffffd"
    assert SET_ZERO_POSITION.hex() == "fffffffffffffffe"


def test_command_golden_bytes() -> None:
    # p = (1 + 12.5) * 65535 / 25 = 35388.9 -> 35388 = 0x8A3C; v = (-2 + 65) * 4095 / 130 = 1984.5 -> 0x7C0;
    # kp = 50 * 4095 / 500 = 409.5 -> 0x199; kd = 1.5 * 4095 / 5 = 1228.5 -> 0x4CC;
    # t = (3 + 18) * 4095 / 36 = 2388.75 -> 0x954.
    data = encode_command(MitCommand(p=1.0, v=-2.0, kp=50.0, kd=1.5, t=3.0), COMMON)
    assert data.hex(" ") == "8a 3c 7c 01 99 4c c9 54"


def test_zero_command_golden_bytes() -> None:
    # Zero sits at 32767.5 / 2047.5 counts: truncation gives 0x7FFF / 0x7FF, as the reference firmware.
    assert encode_command(MitCommand(), COMMON).hex(" ") == "7f ff 7f f0 00 00 07 ff"


def test_velocity_command_golden_bytes_daisy_ranges() -> None:
    # v = (1.5 + 10) * 4095 / 20 = 2354.6 -> 2354 = 0x932; kd = 4 * 4095 / 5 = 3276 = 0xCCC.
    frame = MitProtocol().velocity_frames(MotorSpec(7, DAISY, 4.0), 1.5)[0]
    assert frame.arbitration_id == 7
    assert frame.data.hex(" ") == "7f ff 93 20 00 cc c7 ff"
    assert frame.data == encode_command(MitCommand(v=1.5, kd=4.0), DAISY)


def test_command_round_trip_within_one_count() -> None:
    cmd = MitCommand(p=-3.3, v=7.7, kp=12.0, kd=0.4, t=-5.5)
    back = decode_command(encode_command(cmd, COMMON), COMMON)
    for name in ("p", "v", "kp", "kd", "t"):
        assert abs(getattr(back, name) - getattr(cmd, name)) <= COMMON.quantum(name) + 1e-12, name


def test_command_clamps_out_of_range_values() -> None:
    data = encode_command(MitCommand(p=100.0, v=-100.0, kp=-1.0, kd=99.0, t=0.0), COMMON)
    back = decode_command(data, COMMON)
    assert back.p == pytest.approx(12.5)
    assert back.v == pytest.approx(-65.0)
    assert back.kp == pytest.approx(0.0)
    assert back.kd == pytest.approx(5.0)


def test_command_refuses_nan() -> None:
    with pytest.raises(ValueError, match="NaN"):
        encode_command(MitCommand(v=math.nan), COMMON)


def test_command_never_reads_as_a_special_frame() -> None:
    data = encode_command(MitCommand(p=99, v=99, kp=999, kd=99, t=99), COMMON)
    assert data not in (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO_POSITION)
    assert data.hex() == "fffffffffffffffb"


def test_reply_golden_bytes_and_decode() -> None:
    # id 5; p 1.0 -> 0x8A3C; v -2.0 -> 0x7C0; t 3.0 -> 0x954; 35 deg C -> 75 = 0x4B; error 0.
    fb = MotorFeedback(5, 1.0, -2.0, 3.0, 35.0, 0)
    data = encode_reply(fb, COMMON, 8)
    assert data.hex(" ") == "05 8a 3c 7c 09 54 4b 00"
    back = decode_reply(data, COMMON)
    assert back.motor_id == 5 and back.temperature == 35.0 and back.error == 0
    assert back.position == pytest.approx(1.0, abs=COMMON.quantum("p"))
    assert back.velocity == pytest.approx(-2.0, abs=COMMON.quantum("v"))
    assert back.torque == pytest.approx(3.0, abs=COMMON.quantum("t"))


def test_six_byte_reply_has_no_temperature() -> None:
    data = bytes.fromhex("0c8a3c7c0954")
    back = decode_reply(data, COMMON)
    assert back.motor_id == 12 and back.temperature is None and back.error == 0
    assert encode_reply(MotorFeedback(12, 1.0, -2.0, 3.0), COMMON, 6) == data


def test_reply_error_code_is_decoded() -> None:
    data = encode_reply(MotorFeedback(3, 0.0, 0.0, 0.0, 20.0, 7), COMMON, 8)
    assert decode_reply(data, COMMON).error == 7


@pytest.mark.parametrize("bad", [b"", b"\x01\x02\x03", bytes(7), bytes(9)])
def test_reply_of_wrong_length_is_refused(bad: bytes) -> None:
    with pytest.raises(ValueError):
        decode_reply(bad, COMMON)


def test_scaling_is_monotonic_and_bounded() -> None:
    prev = -1
    for k in range(201):
        x = -12.5 + 25.0 * k / 200
        u = float_to_uint(x, -12.5, 12.5, 16)
        assert 0 <= u <= 0xFFFF and u >= prev
        prev = u
        assert abs(uint_to_float(u, -12.5, 12.5, 16) - x) <= 25.0 / 0xFFFF + 1e-12


def test_ranges_are_checked() -> None:
    with pytest.raises(ValueError, match="min < max"):
        MotorRanges(v_min=1.0, v_max=-1.0)


def test_mit_protocol_parses_only_its_replies() -> None:
    proto = make_protocol("mit", reply_id=0)
    specs = {5: MotorSpec(5, COMMON, 1.0)}
    data = encode_reply(MotorFeedback(5, 0.5, 0.0, 0.0), COMMON, 6)
    assert proto.parse(Frame(0, data), specs) is not None
    assert proto.parse(Frame(1, data), specs) is None  # not the host id
    assert proto.parse(Frame(0, data, extended=True), specs) is None
    other = encode_reply(MotorFeedback(6, 0.5, 0.0, 0.0), COMMON, 6)
    assert proto.parse(Frame(0, other), specs) is None  # not one of ours
    assert proto.enable_frames(specs[5]) == [Frame(5, ENTER_MOTOR_MODE)]
    assert proto.disable_frames(specs[5]) == [Frame(5, EXIT_MOTOR_MODE)]
    query = decode_command(proto.query_frames(specs[5])[0].data, COMMON)
    assert query.kp == 0.0 and query.kd == 0.0  # a query asks no torque


def test_unknown_protocol_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown motor protocol"):
        make_protocol("canopen")


# -- ODrive CANSimple: the second protocol behind the same interface --------------------------------


def test_cansimple_golden_frames() -> None:
    proto = make_protocol("cansimple")
    spec = MotorSpec(3, COMMON, 1.0)
    vel, request = proto.velocity_frames(spec, 2.0 * math.pi)  # 1 turn/s
    assert vel == Frame(0x6D, bytes.fromhex("0000803f00000000"))  # 3 << 5 | 0x00D; float32 1.0, 0.0
    assert request == Frame(0x69, b"", remote=True)  # 3 << 5 | 0x009, remote request
    enable = proto.enable_frames(spec)
    assert [f.arbitration_id for f in enable] == [0x6D, 0x6B, 0x67, 0x69]
    assert enable[1].data == bytes.fromhex("0200000001000000")  # velocity control, passthrough
    assert enable[2].data == bytes.fromhex("08000000")  # closed loop
    assert proto.disable_frames(spec)[0] == Frame(0x67, bytes.fromhex("01000000"))  # idle
    assert proto.query_frames(spec) == [request]


def test_cansimple_parses_encoder_estimates() -> None:
    proto = make_protocol("cansimple")
    specs = {3: MotorSpec(3, COMMON, 1.0)}
    fb = proto.parse(Frame(0x69, bytes.fromhex("0000003f000080be")), specs)  # 0.5 turn, -0.25 turn/s
    assert fb is not None and fb.motor_id == 3
    assert fb.position == pytest.approx(math.pi) and fb.velocity == pytest.approx(-math.pi / 2)
    assert math.isnan(fb.torque)
    assert proto.parse(Frame(0x61, bytes(8)), specs) is None  # a heartbeat, not an estimate
    assert proto.parse(Frame(0x89, bytes(8)), specs) is None  # node 4 is not ours
    assert proto.parse(Frame(0x69, b"", remote=True), specs) is None
    with pytest.raises(ValueError, match="NaN"):
        proto.velocity_frames(specs[3], math.nan)
