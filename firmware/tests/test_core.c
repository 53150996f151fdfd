/* Host unit tests for the portable core.  Tiny harness: CHECK() counts, never aborts.
 * Last line: "test_core: <checks> checks, <failed> failed"; exit status 0 iff none failed. */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "cobs.h"
#include "crc16.h"
#include "mpu9250.h"
#include "protocol.h"
#include "trigger_schedule.h"

static int g_checks;
static int g_failed;

#define CHECK(cond)                                                                \
    do {                                                                           \
        ++g_checks;                                                                \
        if (!(cond)) {                                                             \
            ++g_failed;                                                            \
            fprintf(stderr, "FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond);       \
        }                                                                          \
    } while (0)

#define CHECK_EQ(a, b)                                                             \
    do {                                                                           \
        unsigned long long va_ = (unsigned long long)(a);                          \
        unsigned long long vb_ = (unsigned long long)(b);                          \
        ++g_checks;                                                                \
        if (va_ != vb_) {                                                          \
            ++g_failed;                                                            \
            fprintf(stderr, "FAIL %s:%d: %s == %s (0x%llx != 0x%llx)\n", __FILE__, \
                    __LINE__, #a, #b, va_, vb_);                                   \
        }                                                                          \
    } while (0)

#define CHECK_NEAR(a, b, tol) CHECK(fabs((double)(a) - (double)(b)) <= (tol))

/* ---------------------------------------------------------------- CRC */
static void test_crc(void)
{
    const uint8_t check[] = "123456789";
    CHECK_EQ(kl_crc16(check, 9), 0x29B1u);
    CHECK_EQ(kl_crc16(check, 0), 0xFFFFu);
    /* incremental == one shot */
    CHECK_EQ(kl_crc16_update(kl_crc16(check, 4), check + 4, 5), 0x29B1u);
}

/* ---------------------------------------------------------------- COBS */
static void cobs_vector(const uint8_t *in, size_t n, const uint8_t *want, size_t wn)
{
    uint8_t enc[600];
    uint8_t dec[600];
    size_t elen = 0;
    size_t dlen = 0;
    CHECK_EQ(kl_cobs_encode(in, n, enc, sizeof(enc), &elen), KL_OK);
    CHECK_EQ(elen, wn);
    CHECK(elen == wn && memcmp(enc, want, wn) == 0);
    CHECK(memchr(enc, 0, elen) == NULL);
    CHECK_EQ(kl_cobs_decode(enc, elen, dec, sizeof(dec), &dlen), KL_OK);
    CHECK_EQ(dlen, n);
    CHECK(dlen == n && (n == 0 || memcmp(dec, in, n) == 0));
    /* exact-capacity encode works, one less overflows */
    CHECK_EQ(kl_cobs_encode(in, n, enc, wn, &elen), KL_OK);
    CHECK_EQ(kl_cobs_encode(in, n, enc, wn - 1, &elen), KL_ERR_OVERFLOW);
    if (n > 0) {
        CHECK_EQ(kl_cobs_decode(want, wn, dec, n - 1, &dlen), KL_ERR_OVERFLOW);
    }
}

static void test_cobs(void)
{
    /* Wikipedia "Consistent Overhead Byte Stuffing" encoding examples 1-6 */
    static const uint8_t i1[] = {0x00}, o1[] = {0x01, 0x01};
    static const uint8_t i2[] = {0x00, 0x00}, o2[] = {0x01, 0x01, 0x01};
    static const uint8_t i3[] = {0x00, 0x11, 0x00}, o3[] = {0x01, 0x02, 0x11, 0x01};
    static const uint8_t i4[] = {0x11, 0x22, 0x00, 0x33}, o4[] = {0x03, 0x11, 0x22, 0x02, 0x33};
    static const uint8_t i5[] = {0x11, 0x22, 0x33, 0x44}, o5[] = {0x05, 0x11, 0x22, 0x33, 0x44};
    static const uint8_t i6[] = {0x11, 0x00, 0x00, 0x00}, o6[] = {0x02, 0x11, 0x01, 0x01, 0x01};
    static const uint8_t o0[] = {0x01};
    uint8_t in[300], want[300], dec[8];
    size_t k, dlen;

    cobs_vector(NULL, 0, o0, 1);
    cobs_vector(i1, sizeof i1, o1, sizeof o1);
    cobs_vector(i2, sizeof i2, o2, sizeof o2);
    cobs_vector(i3, sizeof i3, o3, sizeof o3);
    cobs_vector(i4, sizeof i4, o4, sizeof o4);
    cobs_vector(i5, sizeof i5, o5, sizeof o5);
    cobs_vector(i6, sizeof i6, o6, sizeof o6);

    /* 7: 01..FE (254 bytes) -> FF 01..FE */
    for (k = 0; k < 254; ++k) in[k] = (uint8_t)(k + 1);
    want[0] = 0xFF;
    memcpy(want + 1, in, 254);
    cobs_vector(in, 254, want, 255);
    /* 8: 00 01..FE (255 bytes) -> 01 FF 01..FE */
    in[0] = 0;
    for (k = 1; k < 255; ++k) in[k] = (uint8_t)k;
    want[0] = 0x01; want[1] = 0xFF;
    for (k = 1; k < 255; ++k) want[k + 1] = (uint8_t)k;
    cobs_vector(in, 255, want, 256);
    /* 9: 01..FF (255 bytes) -> FF 01..FE 02 FF */
    for (k = 0; k < 255; ++k) in[k] = (uint8_t)(k + 1);
    want[0] = 0xFF;
    for (k = 0; k < 254; ++k) want[k + 1] = (uint8_t)(k + 1);
    want[255] = 0x02; want[256] = 0xFF;
    cobs_vector(in, 255, want, 257);
    /* 10: 02..FF 00 (255 bytes) -> FF 02..FF 01 01 */
    for (k = 0; k < 254; ++k) in[k] = (uint8_t)(k + 2);
    in[254] = 0;
    want[0] = 0xFF;
    for (k = 0; k < 254; ++k) want[k + 1] = (uint8_t)(k + 2);
    want[255] = 0x01; want[256] = 0x01;
    cobs_vector(in, 255, want, 257);
    /* 11: 03..FF 00 01 (255 bytes) -> FE 03..FF 02 01 */
    for (k = 0; k < 253; ++k) in[k] = (uint8_t)(k + 3);
    in[253] = 0; in[254] = 1;
    want[0] = 0xFE;
    for (k = 0; k < 253; ++k) want[k + 1] = (uint8_t)(k + 3);
    want[254] = 0x02; want[255] = 0x01;
    cobs_vector(in, 255, want, 256);

    /* malformed input */
    {
        static const uint8_t z[] = {0x02, 0x00};   /* zero inside */
        static const uint8_t r[] = {0x05, 0x11};   /* code runs past the end */
        static const uint8_t c0[] = {0x00};        /* code 0 */
        CHECK_EQ(kl_cobs_decode(z, 2, dec, sizeof dec, &dlen), KL_ERR_COBS);
        CHECK_EQ(kl_cobs_decode(r, 2, dec, sizeof dec, &dlen), KL_ERR_COBS);
        CHECK_EQ(kl_cobs_decode(c0, 1, dec, sizeof dec, &dlen), KL_ERR_COBS);
        CHECK_EQ(kl_cobs_decode(z, 0, dec, sizeof dec, &dlen), KL_ERR_COBS);
    }
    CHECK_EQ(KL_COBS_MAX_ENCODED(254u), 256u);
}

/* ---------------------------------------------------------------- protocol */
static kl_packet_t sample_packet(uint8_t type)
{
    kl_packet_t p;
    int k;
    memset(&p, 0, sizeof p);
    p.type = type;
    p.seq = 0xBEEF;
    p.t_us = 0x0123456789ABCDEFull;
    switch (type) {
    case KL_PKT_START: p.u.start.rate_millihz = 200000; p.u.start.pulse_width_us = 500; p.u.start.n_frames = 2000; break;
    case KL_PKT_PING: case KL_PKT_PONG: p.u.ping.token = 0xDEADBEEFu; break;
    case KL_PKT_HELLO_REPLY: p.u.hello_reply.protocol_version = KL_PROTOCOL_VERSION; p.u.hello_reply.firmware_version = 0x0102; p.u.hello_reply.board = KL_BOARD_TEENSY41; break;
    case KL_PKT_TRIGGER: p.u.trigger.frame_index = 0xFFFFFFFEu; p.u.trigger.edge_us = 0x1122334455667788ull; break;
    case KL_PKT_IMU: p.u.imu.imu_id = 2; p.u.imu.fsync = 1; for (k = 0; k < 14; ++k) p.u.imu.raw[k] = (uint8_t)(k * 17); break;
    case KL_PKT_STATUS: p.u.status.state = KL_STATE_DONE; p.u.status.frames_requested = 1; p.u.status.triggers_sent = 2; p.u.status.imu_samples = 3; p.u.status.fsync_marks = 4; p.u.status.tx_dropped = 5; break;
    case KL_PKT_ERROR: p.u.error.code = KL_ERR_CRC; p.u.error.detail = 0x87; break;
    default: break;
    }
    return p;
}

static void test_protocol(void)
{
    static const uint8_t types[] = {
#define KL_X_CODE(name, code, dir, len) code,
        KL_PACKET_TABLE(KL_X_CODE)
#undef KL_X_CODE
    };
    uint8_t raw[KL_MAX_RAW_LEN + 4], frame[KL_MAX_FRAME_LEN];
    size_t i, len, flen, max_len = 0;
    kl_packet_t p, q;

    for (i = 0; i < sizeof types; ++i) {
        p = sample_packet(types[i]);
        CHECK_EQ(kl_packet_build(&p, raw, sizeof raw, &len), KL_OK);
        CHECK_EQ(len, KL_HEADER_LEN + (size_t)kl_payload_len(types[i]) + KL_CRC_LEN);
        CHECK(kl_payload_len(types[i]) <= (int)KL_MAX_PAYLOAD);
        if (len > max_len) max_len = len;
        CHECK_EQ(kl_packet_parse(raw, len, &q), KL_OK);
        CHECK(memcmp(&p, &q, sizeof p) == 0);
        CHECK_EQ(kl_packet_encode_frame(&p, frame, sizeof frame, &flen), KL_OK);
        CHECK(flen <= KL_MAX_FRAME_LEN);
        CHECK_EQ(frame[flen - 1], 0);
        CHECK(memchr(frame, 0, flen - 1) == NULL);
        memset(&q, 0xAA, sizeof q);
        CHECK_EQ(kl_packet_decode_frame(frame, flen, &q), KL_OK);
        CHECK(memcmp(&p, &q, sizeof p) == 0);
        CHECK(kl_packet_name(types[i]) != NULL);
        /* too-small buffers */
        CHECK_EQ(kl_packet_build(&p, raw, len - 1, &len), KL_ERR_OVERFLOW);
    }
    CHECK_EQ(max_len, KL_MAX_RAW_LEN);

    /* explicit little-endian layout of a TRIGGER */
    p = sample_packet(KL_PKT_TRIGGER);
    CHECK_EQ(kl_packet_build(&p, raw, sizeof raw, &len), KL_OK);
    CHECK_EQ(raw[0], 0x85); CHECK_EQ(raw[1], 0xEF); CHECK_EQ(raw[2], 0xBE);
    CHECK_EQ(raw[3], 0xEF); CHECK_EQ(raw[10], 0x01);
    CHECK_EQ(raw[11], 0xFE); CHECK_EQ(raw[14], 0xFF);
    CHECK_EQ(raw[15], 0x88); CHECK_EQ(raw[22], 0x11);
    CHECK_EQ(kl_get_u16(raw + len - 2), kl_crc16(raw, len - 2));

    /* validation errors */
    CHECK_EQ(kl_packet_parse(raw, KL_MIN_RAW_LEN - 1, &q), KL_ERR_SHORT);
    raw[5] ^= 0x01;
    CHECK_EQ(kl_packet_parse(raw, len, &q), KL_ERR_CRC);
    raw[5] ^= 0x01;
    raw[0] = 0x42; /* unknown type, with a valid crc */
    kl_put_u16(raw + len - 2, kl_crc16(raw, len - 2));
    CHECK_EQ(kl_packet_parse(raw, len, &q), KL_ERR_UNKNOWN_TYPE);
    raw[0] = KL_PKT_PING; /* known type, wrong length (12-byte payload, wants 4) */
    kl_put_u16(raw + len - 2, kl_crc16(raw, len - 2));
    CHECK_EQ(kl_packet_parse(raw, len, &q), KL_ERR_BAD_LENGTH);
    p.type = 0x42;
    CHECK_EQ(kl_packet_build(&p, raw, sizeof raw, &len), KL_ERR_UNKNOWN_TYPE);
    CHECK_EQ(kl_payload_len(0x42), -1);
    CHECK(kl_packet_name(0x42) == NULL);
    CHECK(strcmp(kl_status_name(KL_ERR_BAD_LENGTH), "BAD_LENGTH") == 0);

    /* sequence numbers wrap */
    {
        kl_seq_t s;
        kl_seq_init(&s);
        CHECK_EQ(kl_seq_take(&s), 0);
        CHECK_EQ(kl_seq_take(&s), 1);
        s.next = 0xFFFF;
        CHECK_EQ(kl_seq_take(&s), 0xFFFF);
        CHECK_EQ(kl_seq_take(&s), 0);
    }

    /* streaming receiver: good, corrupt, good, overflow, good */
    {
        kl_rx_t rx;
        uint8_t stream[512];
        size_t n = 0, j;
        int ok = 0, crc_err = 0, ovf = 0, other = 0, rc;
        kl_rx_init(&rx);
        stream[n++] = 0; /* leading delimiter is harmless */
        p = sample_packet(KL_PKT_IMU);
        kl_packet_encode_frame(&p, stream + n, sizeof stream - n, &flen); n += flen;
        kl_packet_encode_frame(&p, stream + n, sizeof stream - n, &flen);
        stream[n + 4] = (uint8_t)(stream[n + 4] == 0x55 ? 0x56 : 0x55); n += flen;
        kl_packet_encode_frame(&p, stream + n, sizeof stream - n, &flen); n += flen;
        for (j = 0; j < 100; ++j) stream[n++] = 0x33;
        stream[n++] = 0;
        kl_packet_encode_frame(&p, stream + n, sizeof stream - n, &flen); n += flen;
        for (j = 0; j < n; ++j) {
            rc = kl_rx_feed(&rx, stream[j], &q);
            if (rc == KL_OK) { ++ok; CHECK(memcmp(&p, &q, sizeof p) == 0); }
            else if (rc == KL_ERR_CRC || rc == KL_ERR_COBS) ++crc_err;
            else if (rc == KL_ERR_OVERFLOW) ++ovf;
            else if (rc != KL_RX_NONE) ++other;
        }
        CHECK_EQ(ok, 3);
        CHECK_EQ(crc_err, 1);
        CHECK_EQ(ovf, 1);
        CHECK_EQ(other, 0);
    }
}

/* ---------------------------------------------------------------- clock + schedule */
static void test_clock(void)
{
    kl_clock64_t c;
    uint64_t t;
    uint32_t k;
    kl_clock64_init(&c, 0xFFFFFF00u);
    CHECK_EQ(kl_clock_extend(&c, 0xFFFFFF00u), 0xFFFFFF00ull);
    CHECK_EQ(kl_clock_extend(&c, 0xFFFFFFFFu), 0xFFFFFFFFull);
    CHECK_EQ(kl_clock_extend(&c, 0x00000000u), 0x100000000ull); /* the wrap */
    CHECK_EQ(kl_clock_extend(&c, 0x00000010u), 0x100000010ull);
    CHECK_EQ(kl_clock_extend(&c, 0x00000010u), 0x100000010ull); /* same value: no wrap */
    CHECK_EQ(kl_clock_extend(&c, 0x80000000u), 0x180000000ull);
    CHECK_EQ(kl_clock_extend(&c, 0x00000005u), 0x200000005ull); /* second wrap */
    /* step 1 ms through three wraps starting just before one: strictly +1000 each time */
    kl_clock64_init(&c, 0xFFF00000u);
    t = kl_clock_extend(&c, 0xFFF00000u);
    for (k = 1; k <= 13000000u; ++k) {
        uint64_t want = 0xFFF00000ull + 1000ull * (uint64_t)k;
        uint64_t got = kl_clock_extend(&c, (uint32_t)want);
        if (got != want) { CHECK_EQ(got, want); break; }
        t = got;
    }
    CHECK(t > 3ull * ((uint64_t)1 << 32));
}

static void test_schedule(void)
{
    kl_schedule_t s;
    kl_edge_t e;
    uint64_t start = 0xFFFFF000ull; /* edges straddle the 32-bit wrap */
    uint32_t rises = 0, falls = 0;
    uint64_t now;
    int bad = 0;

    CHECK_EQ(kl_schedule_init(&s, 0, 100, 10, 0), KL_ERR_BAD_ARG);
    CHECK_EQ(kl_schedule_init(&s, 200000, 0, 10, 0), KL_ERR_BAD_ARG);
    CHECK_EQ(kl_schedule_init(&s, 200000, 5000, 10, 0), KL_ERR_BAD_ARG); /* = period */
    CHECK_EQ(kl_schedule_init(&s, KL_SCHED_MAX_RATE_MILLIHZ + 1, 10, 10, 0), KL_ERR_BAD_ARG);
    CHECK_EQ(kl_schedule_init(&s, 200000, 4999, 10, 0), KL_OK);

    /* 500 Hz, 2000 frames: exact 2000 µs spacing, pulse 100 µs */
    CHECK_EQ(kl_schedule_init(&s, 500000, 100, 2000, start), KL_OK);
    CHECK_EQ(kl_schedule_next_deadline(&s), start);
    CHECK_EQ(kl_schedule_poll(&s, start - 1, &e), 0);
    for (now = start; !kl_schedule_done(&s); now += 50) {
        while (kl_schedule_poll(&s, now, &e)) {
            if (e.kind == KL_EDGE_RISE) {
                if (e.frame_index != rises || e.t_us != start + 2000ull * rises) ++bad;
                ++rises;
            } else {
                if (e.frame_index != falls || e.t_us != start + 2000ull * falls + 100u) ++bad;
                ++falls;
            }
        }
    }
    CHECK_EQ(bad, 0);
    CHECK_EQ(rises, 2000);
    CHECK_EQ(falls, 2000);
    CHECK_EQ(kl_schedule_next_deadline(&s), UINT64_MAX);

    /* non-integer period: 30 Hz -> 33333.33 µs; no drift after 1e6 frames */
    CHECK_EQ(kl_schedule_init(&s, 30000, 1000, 0, 0), KL_OK);
    CHECK_EQ(kl_schedule_rise_offset_us(&s, 1), 33333u);
    CHECK_EQ(kl_schedule_rise_offset_us(&s, 3), 100000u);
    CHECK_EQ(kl_schedule_rise_offset_us(&s, 3000000), 100000000000ull);
    /* huge frame index does not overflow: 2^32 frames at 0.001 Hz... here 1 mHz */
    CHECK_EQ(kl_schedule_init(&s, 1, 1000, 0, 0), KL_OK);
    CHECK_EQ(kl_schedule_rise_offset_us(&s, 0xFFFFFFFFull), 0xFFFFFFFFull * 1000000000ull);

    /* late wake-up catches up in order; STOP finishes the high pulse */
    CHECK_EQ(kl_schedule_init(&s, 1000000, 100, 0, 0), KL_OK); /* 1 kHz, unbounded */
    CHECK_EQ(kl_schedule_poll(&s, 2500, &e), 1); CHECK_EQ(e.kind, KL_EDGE_RISE); CHECK_EQ(e.t_us, 0);
    CHECK_EQ(kl_schedule_poll(&s, 2500, &e), 1); CHECK_EQ(e.kind, KL_EDGE_FALL); CHECK_EQ(e.t_us, 100);
    CHECK_EQ(kl_schedule_poll(&s, 2500, &e), 1); CHECK_EQ(e.t_us, 1000);
    CHECK_EQ(kl_schedule_poll(&s, 2500, &e), 1); CHECK_EQ(e.t_us, 1100);
    CHECK_EQ(kl_schedule_poll(&s, 2500, &e), 1); CHECK_EQ(e.t_us, 2000); CHECK_EQ(e.frame_index, 2);
    kl_schedule_stop(&s);
    CHECK_EQ(kl_schedule_done(&s), 0);
    CHECK_EQ(kl_schedule_poll(&s, 2500, &e), 1); CHECK_EQ(e.kind, KL_EDGE_FALL); CHECK_EQ(e.t_us, 2100);
    CHECK_EQ(kl_schedule_done(&s), 1);
    CHECK_EQ(kl_schedule_poll(&s, 99999, &e), 0);
}

/* ---------------------------------------------------------------- MPU-9250 */
typedef struct {
    uint8_t reg[128];
    int writes;
    int fail;
} fake_mpu_t;

static int fake_read(void *ctx, uint8_t reg, uint8_t *buf, size_t n)
{
    fake_mpu_t *f = (fake_mpu_t *)ctx;
    if (f->fail || (size_t)reg + n > sizeof f->reg) return -1;
    memcpy(buf, f->reg + reg, n);
    return 0;
}

static int fake_write(void *ctx, uint8_t reg, uint8_t value)
{
    fake_mpu_t *f = (fake_mpu_t *)ctx;
    if (f->fail || reg >= sizeof f->reg) return -1;
    ++f->writes;
    f->reg[reg] = value;
    return 0;
}

static void test_mpu(void)
{
    /* accel x=+1 g at ±2 g (16384), y=-2048, z=0x7FFF; temp 333.87*4 ~ 1335 (=0x0537, LSB 1
     * -> FSYNC set); gyro x=131 (1 dps at 250), y=-32768, z=0x0010 */
    static const uint8_t d[14] = {0x40, 0x00, 0xF8, 0x00, 0x7F, 0xFF, 0x05, 0x37,
                                  0x00, 0x83, 0x80, 0x00, 0x00, 0x10};
    kl_mpu_raw_t r;
    fake_mpu_t f;
    kl_bus_t bus;
    kl_mpu_config_t cfg;
    uint8_t got[14];

    kl_mpu_unpack(d, &r);
    CHECK_EQ((uint16_t)r.accel[0], 16384); CHECK(r.accel[1] == -2048); CHECK(r.accel[2] == 32767);
    CHECK(r.temp == 1335); CHECK_EQ(r.fsync, 1);
    CHECK(r.gyro[0] == 131); CHECK(r.gyro[1] == -32768); CHECK(r.gyro[2] == 16);
    CHECK_NEAR(kl_mpu_accel_g(r.accel[0], KL_ACCEL_2G), 1.0, 1e-6);
    CHECK_NEAR(kl_mpu_accel_g(r.accel[1], KL_ACCEL_16G), -1.0, 1e-6);
    CHECK_NEAR(kl_mpu_accel_g(4096, KL_ACCEL_8G), 1.0, 1e-6);
    CHECK_NEAR(kl_mpu_accel_g(8192, KL_ACCEL_4G), 1.0, 1e-6);
    CHECK_NEAR(kl_mpu_gyro_dps(r.gyro[0], KL_GYRO_250DPS), 1.0, 1e-6);
    CHECK_NEAR(kl_mpu_gyro_dps(655, KL_GYRO_500DPS), 10.0, 1e-5);
    CHECK_NEAR(kl_mpu_gyro_dps(328, KL_GYRO_1000DPS), 10.0, 1e-5);
    CHECK_NEAR(kl_mpu_gyro_dps(r.gyro[1], KL_GYRO_2000DPS), -32768.0 / 16.4, 1e-2);
    CHECK_NEAR(kl_mpu_temp_c(0), 21.0, 1e-6);
    CHECK_NEAR(kl_mpu_temp_c(r.temp), 1335.0 / 333.87 + 21.0, 1e-4);
    CHECK_NEAR(kl_ak8963_ut(100), 15.0, 1e-5);
    CHECK(kl_mpu_gyro_lsb_per_dps((kl_gyro_fs_t)7) == 0.0f);
    {
        uint8_t d2[14];
        memcpy(d2, d, 14);
        d2[7] = 0x36; /* LSB clear */
        kl_mpu_unpack(d2, &r);
        CHECK_EQ(r.fsync, 0);
    }

    memset(&f, 0, sizeof f);
    bus.ctx = &f; bus.read = fake_read; bus.write = fake_write; bus.delay_ms = NULL;
    kl_mpu_default_config(&cfg);
    CHECK_EQ(kl_mpu_init(&bus, &cfg), KL_MPU_ERR_WHO_AM_I);
    f.reg[KL_MPU_WHO_AM_I] = KL_MPU_WHO_AM_I_VALUE;
    CHECK_EQ(kl_mpu_init(&bus, &cfg), KL_MPU_OK);
    CHECK_EQ(f.reg[KL_MPU_CONFIG], 0x09); /* EXT_SYNC_SET=1 (bits 5:3), DLPF 1 */
    CHECK_EQ(f.reg[KL_MPU_GYRO_CONFIG], 0x18);
    CHECK_EQ(f.reg[KL_MPU_ACCEL_CONFIG], 0x18);
    CHECK_EQ(f.reg[KL_MPU_SMPLRT_DIV], 0);
    CHECK_EQ(f.reg[KL_MPU_PWR_MGMT_1], KL_MPU_PWR1_CLKSEL_AUTO);
    memcpy(f.reg + KL_MPU_ACCEL_XOUT_H, d, 14);
    CHECK_EQ(kl_mpu_read_data(&bus, got), KL_MPU_OK);
    CHECK(memcmp(got, d, 14) == 0);
    cfg.gyro_fs = (kl_gyro_fs_t)4;
    CHECK_EQ(kl_mpu_init(&bus, &cfg), KL_MPU_ERR_ARG);
    kl_mpu_default_config(&cfg);
    f.fail = 1;
    CHECK_EQ(kl_mpu_init(&bus, &cfg), KL_MPU_ERR_BUS);
    CHECK_EQ(kl_mpu_read_data(&bus, got), KL_MPU_ERR_BUS);
}

int main(void)
{
    test_crc();
    test_cobs();
    test_protocol();
    test_clock();
    test_schedule();
    test_mpu();
    printf("test_core: %d checks, %d failed\n", g_checks, g_failed);
    return g_failed == 0 ? 0 : 1;
}
