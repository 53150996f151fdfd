/* packet_tool - host CLI over the portable core (used by tests/firmware/test_core.py).
 *
 *   packet_tool describe            JSON: protocol version, packet table, error codes
 *   packet_tool decode              stdin: one hex wire frame per line (trailing 00 optional)
 *                                   stdout: one JSON object per line
 *   packet_tool encode TYPE SEQ T_US [field=value ...]
 *                                   stdout: hex of the wire frame (COBS + 00)
 *   Field names as in firmware/README.md; IMU raw=<28 hex digits>.
 */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol.h"

static int describe(void)
{
    int first = 1;
    printf("{\"protocol_version\":%u,\"header_len\":%u,\"crc_len\":%u,\"max_payload\":%u,"
           "\"max_frame_len\":%u,\"packets\":[",
           KL_PROTOCOL_VERSION, KL_HEADER_LEN, KL_CRC_LEN, KL_MAX_PAYLOAD, KL_MAX_FRAME_LEN);
#define KL_X_DESC(name, code, dir, len)                                                     \
    printf("%s{\"name\":\"%s\",\"code\":%d,\"direction\":\"%s\",\"payload_len\":%d}",      \
           first ? "" : ",", #name, code, #dir, len);                                       \
    first = 0;
    KL_PACKET_TABLE(KL_X_DESC)
#undef KL_X_DESC
    printf("],\"errors\":{");
    first = 1;
#define KL_X_ERR(name, code) printf("%s\"%s\":%d", first ? "" : ",", #name, code); first = 0;
    KL_ERROR_TABLE(KL_X_ERR)
#undef KL_X_ERR
    printf("}}\n");
    return 0;
}

static int hexval(int c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* Parse hex (whitespace ignored) into out; returns byte count or -1. */
static long parse_hex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    int hi = -1;
    for (; *s; ++s) {
        int v;
        if (*s == ' ' || *s == '\t' || *s == '\n' || *s == '\r') continue;
        v = hexval((unsigned char)*s);
        if (v < 0) return -1;
        if (hi < 0) {
            hi = v;
        } else {
            if (n >= cap) return -1;
            out[n++] = (uint8_t)(hi * 16 + v);
            hi = -1;
        }
    }
    return hi < 0 ? (long)n : -1;
}

static void print_fields(const kl_packet_t *p)
{
    int k;
    switch (p->type) {
    case KL_PKT_START:
        printf(",\"rate_millihz\":%" PRIu32 ",\"pulse_width_us\":%" PRIu32 ",\"n_frames\":%" PRIu32,
               p->u.start.rate_millihz, p->u.start.pulse_width_us, p->u.start.n_frames);
        break;
    case KL_PKT_PING:
    case KL_PKT_PONG:
        printf(",\"token\":%" PRIu32, p->u.ping.token);
        break;
    case KL_PKT_HELLO_REPLY:
        printf(",\"protocol_version\":%u,\"firmware_version\":%u,\"board\":%u",
               p->u.hello_reply.protocol_version, p->u.hello_reply.firmware_version,
               p->u.hello_reply.board);
        break;
    case KL_PKT_TRIGGER:
        printf(",\"frame_index\":%" PRIu32 ",\"edge_us\":%" PRIu64, p->u.trigger.frame_index,
               p->u.trigger.edge_us);
        break;
    case KL_PKT_IMU:
        printf(",\"imu_id\":%u,\"fsync\":%u,\"raw\":\"", p->u.imu.imu_id, p->u.imu.fsync);
        for (k = 0; k < (int)KL_IMU_RAW_LEN; ++k) printf("%02x", p->u.imu.raw[k]);
        printf("\"");
        break;
    case KL_PKT_STATUS:
        printf(",\"state\":%u,\"frames_requested\":%" PRIu32 ",\"triggers_sent\":%" PRIu32
               ",\"imu_samples\":%" PRIu32 ",\"fsync_marks\":%" PRIu32 ",\"tx_dropped\":%" PRIu32,
               p->u.status.state, p->u.status.frames_requested, p->u.status.triggers_sent,
               p->u.status.imu_samples, p->u.status.fsync_marks, p->u.status.tx_dropped);
        break;
    case KL_PKT_ERROR:
        printf(",\"code\":%u,\"detail\":%" PRIu32, p->u.error.code, p->u.error.detail);
        break;
    default:
        break;
    }
}

static int decode(void)
{
    char line[4096];
    uint8_t buf[2048];
    kl_packet_t p;
    while (fgets(line, sizeof line, stdin) != NULL) {
        long n = parse_hex(line, buf, sizeof buf);
        int rc;
        if (n < 0) {
            printf("{\"ok\":false,\"error\":\"HEX\"}\n");
            continue;
        }
        rc = kl_packet_decode_frame(buf, (size_t)n, &p);
        if (rc != KL_OK) {
            printf("{\"ok\":false,\"error\":\"%s\",\"error_code\":%d}\n", kl_status_name(rc), rc);
            continue;
        }
        printf("{\"ok\":true,\"type\":\"%s\",\"type_code\":%u,\"seq\":%u,\"t_us\":%" PRIu64,
               kl_packet_name(p.type), p.type, p.seq, p.t_us);
        print_fields(&p);
        printf("}\n");
    }
    return 0;
}

static int type_from_name(const char *s, uint8_t *type)
{
#define KL_X_LOOKUP(name, code, dir, len) if (strcmp(s, #name) == 0) { *type = code; return 0; }
    KL_PACKET_TABLE(KL_X_LOOKUP)
#undef KL_X_LOOKUP
    return -1;
}

static int set_field(kl_packet_t *p, const char *key, const char *val)
{
    unsigned long long v = strtoull(val, NULL, 0);
#define F(pkt_type, fname, lvalue, ctype)                                    \
    if (p->type == (pkt_type) && strcmp(key, fname) == 0) {                  \
        lvalue = (ctype)v;                                                   \
        return 0;                                                            \
    }
    F(KL_PKT_START, "rate_millihz", p->u.start.rate_millihz, uint32_t)
    F(KL_PKT_START, "pulse_width_us", p->u.start.pulse_width_us, uint32_t)
    F(KL_PKT_START, "n_frames", p->u.start.n_frames, uint32_t)
    F(KL_PKT_PING, "token", p->u.ping.token, uint32_t)
    F(KL_PKT_PONG, "token", p->u.ping.token, uint32_t)
    F(KL_PKT_HELLO_REPLY, "protocol_version", p->u.hello_reply.protocol_version, uint16_t)
    F(KL_PKT_HELLO_REPLY, "firmware_version", p->u.hello_reply.firmware_version, uint16_t)
    F(KL_PKT_HELLO_REPLY, "board", p->u.hello_reply.board, uint8_t)
    F(KL_PKT_TRIGGER, "frame_index", p->u.trigger.frame_index, uint32_t)
    F(KL_PKT_TRIGGER, "edge_us", p->u.trigger.edge_us, uint64_t)
    F(KL_PKT_IMU, "imu_id", p->u.imu.imu_id, uint8_t)
    F(KL_PKT_IMU, "fsync", p->u.imu.fsync, uint8_t)
    F(KL_PKT_STATUS, "state", p->u.status.state, uint8_t)
    F(KL_PKT_STATUS, "frames_requested", p->u.status.frames_requested, uint32_t)
    F(KL_PKT_STATUS, "triggers_sent", p->u.status.triggers_sent, uint32_t)
    F(KL_PKT_STATUS, "imu_samples", p->u.status.imu_samples, uint32_t)
    F(KL_PKT_STATUS, "fsync_marks", p->u.status.fsync_marks, uint32_t)
    F(KL_PKT_STATUS, "tx_dropped", p->u.status.tx_dropped, uint32_t)
    F(KL_PKT_ERROR, "code", p->u.error.code, uint16_t)
    F(KL_PKT_ERROR, "detail", p->u.error.detail, uint32_t)
#undef F
    if (p->type == KL_PKT_IMU && strcmp(key, "raw") == 0) {
        return parse_hex(val, p->u.imu.raw, KL_IMU_RAW_LEN) == (long)KL_IMU_RAW_LEN ? 0 : -1;
    }
    return -1;
}

static int encode(int argc, char **argv)
{
    kl_packet_t p;
    uint8_t frame[KL_MAX_FRAME_LEN];
    size_t len = 0, k;
    int i, rc;
    if (argc < 3) {
        fprintf(stderr, "usage: packet_tool encode TYPE SEQ T_US [field=value ...]\n");
        return 2;
    }
    memset(&p, 0, sizeof p);
    if (type_from_name(argv[0], &p.type) != 0) {
        fprintf(stderr, "packet_tool: unknown type %s\n", argv[0]);
        return 2;
    }
    p.seq = (uint16_t)strtoul(argv[1], NULL, 0);
    p.t_us = (uint64_t)strtoull(argv[2], NULL, 0);
    for (i = 3; i < argc; ++i) {
        char key[64];
        const char *eq = strchr(argv[i], '=');
        size_t kl = eq ? (size_t)(eq - argv[i]) : 0;
        if (eq == NULL || kl >= sizeof key) {
            fprintf(stderr, "packet_tool: bad field %s\n", argv[i]);
            return 2;
        }
        memcpy(key, argv[i], kl);
        key[kl] = 0;
        if (set_field(&p, key, eq + 1) != 0) {
            fprintf(stderr, "packet_tool: bad field %s for %s\n", argv[i], argv[0]);
            return 2;
        }
    }
    rc = kl_packet_encode_frame(&p, frame, sizeof frame, &len);
    if (rc != KL_OK) {
        fprintf(stderr, "packet_tool: encode failed: %s\n", kl_status_name(rc));
        return 1;
    }
    for (k = 0; k < len; ++k) printf("%02x", frame[k]);
    printf("\n");
    return 0;
}

int main(int argc, char **argv)
{
    if (argc >= 2 && strcmp(argv[1], "describe") == 0) return describe();
    if (argc >= 2 && strcmp(argv[1], "decode") == 0) return decode();
    if (argc >= 2 && strcmp(argv[1], "encode") == 0) return encode(argc - 2, argv + 2);
    fprintf(stderr, "usage: packet_tool describe | decode | encode TYPE SEQ T_US [k=v ...]\n");
    return 2;
}
