"""How ArduPilot Rover reads an RC pulse and a MANUAL_CONTROL axis: an independent model, for the tests.

Transcribed from ArduPilot's source in its own arithmetic (int16 pulses, float32
quotients, truncation when a float is stored in an int16), not from the bridge:
- RC_Channel::pwm_to_angle_dz_trim (libraries/RC_Channel/RC_Channel.cpp), stored as
  the int16 control_in by RC_Channel::update;
- GCS_MAVLINK::manual_override (libraries/GCS_MAVLink/GCS_Common.cpp), called by
  Rover's handle_manual_control_axes with offset 1000 and scaler 2000;
- Rover::set_control_channels: steering is an angle channel of 4500 (centidegrees),
  throttle one of 100 (per cent).
"""

import numpy as np

STEERING_HIGH = 4500
THROTTLE_HIGH = 100
_F = np.float32


def pwm_to_angle(pwm, rc_min, rc_trim, rc_max, dz, high):
    """RC_Channel::pwm_to_angle_dz_trim(dz, trim) of a channel that is not reversed (a float32)."""
    trim_high, trim_low = rc_trim + dz, rc_trim - dz
    r_in = min(max(pwm, rc_min), rc_max)
    if r_in > trim_high and rc_max != trim_high:
        return _F(high) * _F(r_in - trim_high) / _F(rc_max - trim_high)
    if r_in < trim_low and trim_low != rc_min:
        return _F(high) * _F(r_in - trim_low) / _F(trim_low - rc_min)
    return _F(0.0)


def control_in(pwm, rc_min, rc_trim, rc_max, dz, high):
    """What Rover's modes read: the angle stored in an int16, so truncated towards zero."""
    return int(pwm_to_angle(pwm, rc_min, rc_trim, rc_max, dz, high))


def manual_override_pwm(value, rc_min, rc_max):
    """The RC override a MANUAL_CONTROL axis becomes: radio_min + (radio_max - radio_min) * (value + 1000) / 2000."""
    if value == 32767:  # INT16_MAX: the axis is unused, the override released
        return 0
    return int(_F(rc_min) + _F((rc_max - rc_min) * (value + 1000)) / _F(2000.0))


def skid_steer(steering_control_in, throttle_control_in):
    """AP_MotorsUGV::output_skid_steering within full output (no saturation, thrust asymmetry 1): (left, right)."""
    steering = steering_control_in / STEERING_HIGH
    throttle = throttle_control_in / THROTTLE_HIGH
    return throttle + steering, throttle - steering
