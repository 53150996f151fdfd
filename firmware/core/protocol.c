#include "protocol.h"

#include <string.h>

#include "cobs.h"
#include "crc16.h"

const char *kl_status_name(int status)
{
    switch (status) {
#define KL_X_NAME(name, code) case code: return #name;
        KL_ERROR_TABLE(KL_X_NAME)
#undef KL_X_NAME
    default:
        return "?";
    }
}

int kl_payload_len(uint8_t type)
{
    switch (type) {
#define KL_X_LEN(name, code, dir, len) case code: return len;
        KL_PACKET_TABLE(KL_X_LEN)
#undef KL_X_LEN
    default:
        return -1;
    }
}

const char *kl_packet_name(uint8_t type)
{
    switch (type) {
#define KL_X_PNAME(name, code, dir, len) case code: return #name;
        KL_PACKET_TABLE(KL_X_PNAME)
#undef KL_X_PNAME
    default:
        return NULL;
    }
}

void kl_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

void kl_put_u32(uint8_t *p, uint32_t v)
{
    int i;
    for (i = 0; i < 4; ++i) {
        p[i] = (uint8_t)((v >> (8 * i)) & 0xFFu);
    }
}

void kl_put_u64(uint8_t *p, uint64_t v)
{
    int i;
    for (i = 0; i < 8; ++i) {
        p[i] = (uint8_t)((v >> (8 * i)) & 0xFFu);
    }
}

uint16_t kl_get_u16(const uint8_t *p)
{
    return (uint16_t)((uint16_t)p[0] | ((uint16_t)p[1] << 8));
}

uint32_t kl_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

uint64_t kl_get_u64(const uint8_t *p)
{
    uint64_t v = 0;
    int i;
    for (i = 7; i >= 0; --i) {
        v = (v << 8) | p[i];
    }
    return v;
}

static void put_payload(const kl_packet_t *pkt, uint8_t *p)
{
    switch (pkt->type) {
    case KL_PKT_START:
        kl_put_u32(p + 0, pkt->u.start.rate_millihz);
        kl_put_u32(p + 4, pkt->u.start.pulse_width_us);
        kl_put_u32(p + 8, pkt->u.start.n_frames);
        break;
    case KL_PKT_PING:
    case KL_PKT_PONG:
        kl_put_u32(p, pkt->u.ping.token);
        break;
    case KL_PKT_HELLO_REPLY:
        kl_put_u16(p + 0, pkt->u.hello_reply.protocol_version);
        kl_put_u16(p + 2, pkt->u.hello_reply.firmware_version);
        p[4] = pkt->u.hello_reply.board;
        break;
    case KL_PKT_TRIGGER:
        kl_put_u32(p + 0, pkt->u.trigger.frame_index);
        kl_put_u64(p + 4, pkt->u.trigger.edge_us);
        break;
    case KL_PKT_IMU:
        p[0] = pkt->u.imu.imu_id;
        p[1] = pkt->u.imu.fsync;
        memcpy(p + 2, pkt->u.imu.raw, KL_IMU_RAW_LEN);
        break;
    case KL_PKT_STATUS:
        p[0] = pkt->u.status.state;
        kl_put_u32(p + 1, pkt->u.status.frames_requested);
        kl_put_u32(p + 5, pkt->u.status.triggers_sent);
        kl_put_u32(p + 9, pkt->u.status.imu_samples);
        kl_put_u32(p + 13, pkt->u.status.fsync_marks);
        kl_put_u32(p + 17, pkt->u.status.tx_dropped);
        break;
    case KL_PKT_ERROR:
        kl_put_u16(p + 0, pkt->u.error.code);
        kl_put_u32(p + 2, pkt->u.error.detail);
        break;
    default: /* HELLO, STOP, GET_STATUS: no payload */
        break;
    }
}

static void get_payload(kl_packet_t *pkt, const uint8_t *p)
{
    switch (pkt->type) {
    case KL_PKT_START:
        pkt->u.start.rate_millihz = kl_get_u32(p + 0);
        pkt->u.start.pulse_width_us = kl_get_u32(p + 4);
        pkt->u.start.n_frames = kl_get_u32(p + 8);
        break;
    case KL_PKT_PING:
    case KL_PKT_PONG:
        pkt->u.ping.token = kl_get_u32(p);
        break;
    case KL_PKT_HELLO_REPLY:
        pkt->u.hello_reply.protocol_version = kl_get_u16(p + 0);
        pkt->u.hello_reply.firmware_version = kl_get_u16(p + 2);
        pkt->u.hello_reply.board = p[4];
        break;
    case KL_PKT_TRIGGER:
        pkt->u.trigger.frame_index = kl_get_u32(p + 0);
        pkt->u.trigger.edge_us = kl_get_u64(p + 4);
        break;
    case KL_PKT_IMU:
        pkt->u.imu.imu_id = p[0];
        pkt->u.imu.fsync = p[1];
        memcpy(pkt->u.imu.raw, p + 2, KL_IMU_RAW_LEN);
        break;
    case KL_PKT_STATUS:
        pkt->u.status.state = p[0];
        pkt->u.status.frames_requested = kl_get_u32(p + 1);
        pkt->u.status.triggers_sent = kl_get_u32(p + 5);
        pkt->u.status.imu_samples = kl_get_u32(p + 9);
        pkt->u.status.fsync_marks = kl_get_u32(p + 13);
        pkt->u.status.tx_dropped = kl_get_u32(p + 17);
        break;
    case KL_PKT_ERROR:
        pkt->u.error.code = kl_get_u16(p + 0);
        pkt->u.error.detail = kl_get_u32(p + 2);
        break;
    default:
        break;
    }
}

int kl_packet_build(const kl_packet_t *pkt, uint8_t *raw, size_t cap, size_t *len)
{
    int plen;
    size_t total;
    uint16_t crc;

    if (pkt == NULL || raw == NULL || len == NULL) {
        return KL_ERR_BAD_ARG;
    }
    plen = kl_payload_len(pkt->type);
    if (plen < 0) {
        return KL_ERR_UNKNOWN_TYPE;
    }
    total = KL_HEADER_LEN + (size_t)plen + KL_CRC_LEN;
    if (cap < total) {
        return KL_ERR_OVERFLOW;
    }
    raw[0] = pkt->type;
    kl_put_u16(raw + 1, pkt->seq);
    kl_put_u64(raw + 3, pkt->t_us);
    put_payload(pkt, raw + KL_HEADER_LEN);
    crc = kl_crc16(raw, KL_HEADER_LEN + (size_t)plen);
    kl_put_u16(raw + KL_HEADER_LEN + plen, crc);
    *len = total;
    return KL_OK;
}

int kl_packet_parse(const uint8_t *raw, size_t n, kl_packet_t *pkt)
{
    int plen;
    uint16_t crc;

    if (raw == NULL || pkt == NULL) {
        return KL_ERR_BAD_ARG;
    }
    if (n < KL_MIN_RAW_LEN) {
        return KL_ERR_SHORT;
    }
    crc = kl_crc16(raw, n - KL_CRC_LEN);
    if (crc != kl_get_u16(raw + n - KL_CRC_LEN)) {
        return KL_ERR_CRC;
    }
    plen = kl_payload_len(raw[0]);
    if (plen < 0) {
        return KL_ERR_UNKNOWN_TYPE;
    }
    if (n != KL_HEADER_LEN + (size_t)plen + KL_CRC_LEN) {
        return KL_ERR_BAD_LENGTH;
    }
    memset(pkt, 0, sizeof(*pkt));
    pkt->type = raw[0];
    pkt->seq = kl_get_u16(raw + 1);
    pkt->t_us = kl_get_u64(raw + 3);
    get_payload(pkt, raw + KL_HEADER_LEN);
    return KL_OK;
}

int kl_packet_encode_frame(const kl_packet_t *pkt, uint8_t *out, size_t cap, size_t *len)
{
    uint8_t raw[KL_MAX_RAW_LEN];
    size_t raw_len = 0;
    size_t enc_len = 0;
    int rc;

    if (out == NULL || len == NULL) {
        return KL_ERR_BAD_ARG;
    }
    rc = kl_packet_build(pkt, raw, sizeof(raw), &raw_len);
    if (rc != KL_OK) {
        return rc;
    }
    if (cap < 1) {
        return KL_ERR_OVERFLOW;
    }
    rc = kl_cobs_encode(raw, raw_len, out, cap - 1, &enc_len);
    if (rc != KL_OK) {
        return rc;
    }
    out[enc_len] = 0;
    *len = enc_len + 1;
    return KL_OK;
}

int kl_packet_decode_frame(const uint8_t *frame, size_t n, kl_packet_t *pkt)
{
    uint8_t raw[KL_MAX_RAW_LEN];
    size_t raw_len = 0;
    int rc;

    if (frame == NULL || pkt == NULL) {
        return KL_ERR_BAD_ARG;
    }
    if (n > 0 && frame[n - 1] == 0) {
        --n;
    }
    rc = kl_cobs_decode(frame, n, raw, sizeof(raw), &raw_len);
    if (rc != KL_OK) {
        return rc;
    }
    return kl_packet_parse(raw, raw_len, pkt);
}

void kl_seq_init(kl_seq_t *s)
{
    s->next = 0;
}

uint16_t kl_seq_take(kl_seq_t *s)
{
    uint16_t v = s->next;
    s->next = (uint16_t)(s->next + 1u);
    return v;
}

void kl_rx_init(kl_rx_t *rx)
{
    rx->n = 0;
    rx->overflow = 0;
}

int kl_rx_feed(kl_rx_t *rx, uint8_t byte, kl_packet_t *pkt)
{
    int rc;
    if (byte != 0) {
        if (rx->n < sizeof(rx->buf)) {
            rx->buf[rx->n++] = byte;
        } else {
            rx->overflow = 1;
        }
        return KL_RX_NONE;
    }
    if (rx->overflow) {
        kl_rx_init(rx);
        return KL_ERR_OVERFLOW;
    }
    if (rx->n == 0) {
        return KL_RX_NONE;
    }
    rc = kl_packet_decode_frame(rx->buf, rx->n, pkt);
    kl_rx_init(rx);
    return rc;
}
