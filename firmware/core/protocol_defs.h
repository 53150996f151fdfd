/* protocol_defs.h - THE single C definition of the Teensy link protocol table.
 *
 * Mirrored by acq/teensy_protocol.py and documented in firmware/README.md; the test
 * tests/firmware/test_core.py compares all three (via `packet_tool describe`).
 *
 * Packet on the wire:  COBS( type u8 | seq u16 | t_us u64 | payload | crc16 u16 ) 0x00
 * All integers little-endian; crc16 = CRC-16/CCITT-FALSE over type..payload.
 *
 * X(NAME, code, direction, payload_len)
 *   direction: H2D = host -> device, D2H = device -> host.
 *   Codes with the high bit set travel device -> host.
 */
#ifndef KL_PROTOCOL_DEFS_H
#define KL_PROTOCOL_DEFS_H

#define KL_PROTOCOL_VERSION 1u

#define KL_PACKET_TABLE(X)                 \
    X(HELLO,       0x01, H2D, 0)           \
    X(START,       0x02, H2D, 12)          \
    X(STOP,        0x03, H2D, 0)           \
    X(PING,        0x04, H2D, 4)           \
    X(GET_STATUS,  0x05, H2D, 0)           \
    X(HELLO_REPLY, 0x81, D2H, 5)           \
    X(PONG,        0x84, D2H, 4)           \
    X(TRIGGER,     0x85, D2H, 12)          \
    X(IMU,         0x86, D2H, 16)          \
    X(STATUS,      0x87, D2H, 21)          \
    X(ERROR,       0x8F, D2H, 6)

/* Payload layouts (offsets in bytes, little-endian):
 *   START       rate_millihz u32 @0, pulse_width_us u32 @4, n_frames u32 @8 (0 = until STOP)
 *   PING        token u32 @0
 *   HELLO_REPLY protocol_version u16 @0, firmware_version u16 @2, board u8 @4
 *   PONG        token u32 @0 (echo of PING; header t_us = device time of the reply)
 *   TRIGGER     frame_index u32 @0, edge_us u64 @4 (rising edge, device 64-bit µs)
 *   IMU         imu_id u8 @0, fsync u8 @1, raw[14] @2 (MPU-9250 regs 0x3B..0x48, as read)
 *   STATUS      state u8 @0, frames_requested u32 @1, triggers_sent u32 @5,
 *               imu_samples u32 @9, fsync_marks u32 @13, tx_dropped u32 @17
 *   ERROR       code u16 @0 (kl_status), detail u32 @2 (e.g. offending type code)
 */

#define KL_HEADER_LEN 11u /* type + seq + t_us */
#define KL_CRC_LEN 2u
#define KL_MAX_PAYLOAD 21u
#define KL_MIN_RAW_LEN (KL_HEADER_LEN + KL_CRC_LEN)
#define KL_MAX_RAW_LEN (KL_HEADER_LEN + KL_MAX_PAYLOAD + KL_CRC_LEN)
/* COBS of the largest raw packet plus the 0x00 delimiter. */
#define KL_MAX_FRAME_LEN (KL_MAX_RAW_LEN + KL_MAX_RAW_LEN / 254u + 1u + 1u)

#define KL_IMU_RAW_LEN 14u

/* STATUS.state values */
#define KL_STATE_IDLE 0u
#define KL_STATE_RUNNING 1u
#define KL_STATE_DONE 2u

/* HELLO_REPLY.board values */
#define KL_BOARD_HOST 0u
#define KL_BOARD_TEENSY36 36u
#define KL_BOARD_TEENSY40 40u
#define KL_BOARD_TEENSY41 41u

#endif
