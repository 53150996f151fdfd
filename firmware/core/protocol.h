/* protocol.h - build / parse Teensy link packets (portable C99, no malloc).
 * The packet table lives in protocol_defs.h; error codes in kl_status.h. */
#ifndef KL_PROTOCOL_H
#define KL_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#include "kl_status.h"
#include "protocol_defs.h"

enum kl_packet_type {
#define KL_X_TYPE(name, code, dir, len) KL_PKT_##name = code,
    KL_PACKET_TABLE(KL_X_TYPE)
#undef KL_X_TYPE
};

typedef struct { uint32_t rate_millihz, pulse_width_us, n_frames; } kl_start_t;
typedef struct { uint32_t token; } kl_ping_t;
typedef struct { uint16_t protocol_version, firmware_version; uint8_t board; } kl_hello_reply_t;
typedef struct { uint32_t frame_index; uint64_t edge_us; } kl_trigger_t;
typedef struct { uint8_t imu_id, fsync; uint8_t raw[KL_IMU_RAW_LEN]; } kl_imu_t;
typedef struct {
    uint8_t state;
    uint32_t frames_requested, triggers_sent, imu_samples, fsync_marks, tx_dropped;
} kl_status_t;
typedef struct { uint16_t code; uint32_t detail; } kl_error_t;

typedef struct {
    uint8_t type;
    uint16_t seq;
    uint64_t t_us;
    union {
        kl_start_t start;
        kl_ping_t ping; /* also PONG */
        kl_hello_reply_t hello_reply;
        kl_trigger_t trigger;
        kl_imu_t imu;
        kl_status_t status;
        kl_error_t error;
    } u;
} kl_packet_t;

/* Payload length for a type code, or -1 when the type is unknown. */
int kl_payload_len(uint8_t type);
/* Name ("TRIGGER") of a type code, or NULL when unknown. */
const char *kl_packet_name(uint8_t type);

/* Serialise to raw bytes (header | payload | crc, little-endian).  Returns KL_OK,
 * KL_ERR_UNKNOWN_TYPE or KL_ERR_OVERFLOW. */
int kl_packet_build(const kl_packet_t *pkt, uint8_t *raw, size_t cap, size_t *len);

/* Validate and parse raw bytes.  Errors, checked in this order: KL_ERR_SHORT (< 13 bytes),
 * KL_ERR_CRC, KL_ERR_UNKNOWN_TYPE, KL_ERR_BAD_LENGTH. */
int kl_packet_parse(const uint8_t *raw, size_t n, kl_packet_t *pkt);

/* Build + COBS + trailing 0x00 delimiter.  cap >= KL_MAX_FRAME_LEN always suffices. */
int kl_packet_encode_frame(const kl_packet_t *pkt, uint8_t *out, size_t cap, size_t *len);

/* COBS-decode one frame (a trailing 0x00 delimiter is allowed and ignored) and parse it.
 * Adds KL_ERR_COBS / KL_ERR_OVERFLOW (frame longer than any packet) to the parse errors. */
int kl_packet_decode_frame(const uint8_t *frame, size_t n, kl_packet_t *pkt);

/* Sequence counter: each direction numbers its packets 0, 1, ... wrapping at 65536. */
typedef struct { uint16_t next; } kl_seq_t;
void kl_seq_init(kl_seq_t *s);
uint16_t kl_seq_take(kl_seq_t *s);

/* Byte-at-a-time receiver (device side, or any stream).  Accumulates until 0x00. */
typedef struct {
    uint8_t buf[KL_MAX_FRAME_LEN];
    size_t n;
    int overflow; /* the current frame exceeded buf; it is dropped at its delimiter */
} kl_rx_t;

#define KL_RX_NONE (-1) /* no complete frame yet */

void kl_rx_init(kl_rx_t *rx);
/* Feed one byte.  Returns KL_RX_NONE, KL_OK (a packet was parsed into *pkt) or an error
 * code for a bad frame (the receiver is already resynchronised at the delimiter).
 * Empty frames (two 0x00 in a row) are ignored. */
int kl_rx_feed(kl_rx_t *rx, uint8_t byte, kl_packet_t *pkt);

/* Little-endian helpers (explicit byte packing, no type punning). */
void kl_put_u16(uint8_t *p, uint16_t v);
void kl_put_u32(uint8_t *p, uint32_t v);
void kl_put_u64(uint8_t *p, uint64_t v);
uint16_t kl_get_u16(const uint8_t *p);
uint32_t kl_get_u32(const uint8_t *p);
uint64_t kl_get_u64(const uint8_t *p);

#endif
