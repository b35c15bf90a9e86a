"""Xsens MT binary protocol: the message ids, data ids (XDI) and number
formats (MT Low-Level Communication Protocol), shared by the decoder
(:mod:`arcs.io.xsens`) and the encoder (:mod:`arcs.io.xsens_encode`).
"""

from __future__ import annotations

import numpy as np

PREAMBLE = 0xFA
BID_MASTER = 0xFF
# The MT protocol caps DATA at 2048 bytes in extended-length messages; a
# candidate that claims more is garbage, not a message to wait for.
MAX_DATA = 2048
# SampleTimeFine counts at 10 kHz (contract 1.2).
STF_HZ = 10_000

# Message identifiers (MT Low-Level Communication Protocol, message list).
MID_REQ_DID = 0x00
MID_DEVICE_ID = 0x01
MID_GOTO_MEASUREMENT = 0x10
MID_GOTO_MEASUREMENT_ACK = 0x11
MID_REQ_FW_REV = 0x12
MID_FIRMWARE_REV = 0x13
MID_REQ_PRODUCT_CODE = 0x1C
MID_PRODUCT_CODE = 0x1D
MID_GOTO_CONFIG = 0x30
MID_GOTO_CONFIG_ACK = 0x31
MID_MTDATA2 = 0x36
MID_WAKEUP = 0x3E
MID_WAKEUP_ACK = 0x3F
MID_RESET = 0x40
MID_RESET_ACK = 0x41
MID_ERROR = 0x42
MID_SET_OUTPUT_CONFIGURATION = 0xC0
MID_SET_OUTPUT_CONFIGURATION_ACK = 0xC1

MID_NAMES = {
    MID_REQ_DID: "ReqDID", MID_DEVICE_ID: "DeviceID",
    MID_GOTO_MEASUREMENT: "GoToMeasurement", MID_GOTO_MEASUREMENT_ACK: "GoToMeasurementAck",
    MID_REQ_FW_REV: "ReqFWRev", MID_FIRMWARE_REV: "FirmwareRev",
    MID_REQ_PRODUCT_CODE: "ReqProductCode", MID_PRODUCT_CODE: "ProductCode",
    MID_GOTO_CONFIG: "GoToConfig", MID_GOTO_CONFIG_ACK: "GoToConfigAck",
    MID_MTDATA2: "MTData2", 0x32: "MTData", MID_WAKEUP: "WakeUp", MID_WAKEUP_ACK: "WakeUpAck",
    MID_RESET: "Reset", MID_RESET_ACK: "ResetAck", MID_ERROR: "Error",
    MID_SET_OUTPUT_CONFIGURATION: "SetOutputConfiguration",
    MID_SET_OUTPUT_CONFIGURATION_ACK: "SetOutputConfigurationAck",
}

# Data identifiers (XDI) with the format nibble cleared (XsDataIdentifier).
XDI_PACKET_COUNTER = 0x1020
XDI_SAMPLE_TIME_FINE = 0x1060
XDI_QUATERNION = 0x2010
XDI_EULER_ANGLES = 0x2030
XDI_ACCELERATION = 0x4020
XDI_RATE_OF_TURN = 0x8020
FMT_FLOAT32 = 0x0
FMT_FP1220 = 0x1
FMT_FP1632 = 0x2
FMT_FLOAT64 = 0x3

# XDI -> (output field, number format of the payload, number of values).
# Orientation only in ENU (coordinate bits 0): NED/NWU would need a frame
# change the contract does not define, so they are skipped and counted.
# Number formats (XDI bits 0-1): f32, f64 big-endian; fp12.20 a signed
# 32-bit value / 2**20; fp16.32 six bytes, the u32 fraction then the i16
# integer part, value = integer + fraction / 2**32 (XsMessage getDataFP1632).
_FORMATS = {FMT_FLOAT32: ">f4", FMT_FP1220: "fp1220", FMT_FP1632: "fp1632", FMT_FLOAT64: ">f8"}
_FP1632 = np.dtype([("frac", ">u4"), ("int", ">i2")])
_SIZE = {">u2": 2, ">u4": 4, ">f4": 4, ">f8": 8, "fp1220": 4, "fp1632": 6}
_KNOWN = {
    XDI_PACKET_COUNTER: ("packet_counter", ">u2", 1),
    XDI_SAMPLE_TIME_FINE: ("sample_time_fine", ">u4", 1),
}
for _xdi, _name, _w in ((XDI_EULER_ANGLES, "euler_deg", 3), (XDI_QUATERNION, "quat", 4),
                        (XDI_ACCELERATION, "acc", 3), (XDI_RATE_OF_TURN, "gyr", 3)):
    for _fmt, _code in _FORMATS.items():
        _KNOWN[_xdi | _fmt] = (_name, _code, _w)
_VECTORS = {"euler_deg": 3, "quat": 4, "acc": 3, "gyr": 3}
