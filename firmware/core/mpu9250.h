/* mpu9250.h - MPU-9250 register constants, raw-sample conversion, and a driver over an
 * abstract register bus (no hardware access here; the sketch supplies SPI/I2C callbacks).
 * Values from ../shared/design/hardware.md ("MPU-9250") and the register map. */
#ifndef KL_MPU9250_H
#define KL_MPU9250_H

#include <stddef.h>
#include <stdint.h>

/* Registers */
#define KL_MPU_SMPLRT_DIV 0x19u
#define KL_MPU_CONFIG 0x1Au
#define KL_MPU_GYRO_CONFIG 0x1Bu
#define KL_MPU_ACCEL_CONFIG 0x1Cu
#define KL_MPU_ACCEL_CONFIG2 0x1Du
#define KL_MPU_INT_PIN_CFG 0x37u
#define KL_MPU_INT_ENABLE 0x38u
#define KL_MPU_ACCEL_XOUT_H 0x3Bu /* first of the 14 data bytes 0x3B..0x48 */
#define KL_MPU_TEMP_OUT_H 0x41u
#define KL_MPU_TEMP_OUT_L 0x42u
#define KL_MPU_GYRO_XOUT_H 0x43u
#define KL_MPU_USER_CTRL 0x6Au
#define KL_MPU_PWR_MGMT_1 0x6Bu
#define KL_MPU_PWR_MGMT_2 0x6Cu
#define KL_MPU_WHO_AM_I 0x75u
#define KL_MPU_WHO_AM_I_VALUE 0x71u

#define KL_MPU_DATA_LEN 14u
#define KL_MPU_SPI_READ 0x80u /* SPI: register address | 0x80 = read */

/* Bit fields */
#define KL_MPU_PWR1_RESET 0x80u
#define KL_MPU_PWR1_CLKSEL_AUTO 0x01u
#define KL_MPU_CONFIG_EXT_SYNC_SHIFT 3u
#define KL_MPU_EXT_SYNC_TEMP_OUT_L 1u /* EXT_SYNC_SET = 1: FSYNC -> TEMP_OUT_L bit 0 */
#define KL_MPU_FS_SHIFT 3u            /* GYRO_CONFIG / ACCEL_CONFIG full-scale bits [4:3] */
#define KL_MPU_USER_CTRL_I2C_IF_DIS 0x10u

/* AK8963 magnetometer */
#define KL_AK8963_CNTL1 0x0Au
#define KL_AK8963_CNTL1_16BIT_100HZ 0x16u
#define KL_AK8963_UT_PER_COUNT 0.15f

typedef enum { KL_GYRO_250DPS = 0, KL_GYRO_500DPS, KL_GYRO_1000DPS, KL_GYRO_2000DPS } kl_gyro_fs_t;
typedef enum { KL_ACCEL_2G = 0, KL_ACCEL_4G, KL_ACCEL_8G, KL_ACCEL_16G } kl_accel_fs_t;

/* One sample decoded from the 14 data bytes (big-endian int16 each). */
typedef struct {
    int16_t accel[3];
    int16_t temp;
    int16_t gyro[3];
    uint8_t fsync; /* TEMP_OUT_L bit 0 (with EXT_SYNC_SET = 1) */
} kl_mpu_raw_t;

void kl_mpu_unpack(const uint8_t data[KL_MPU_DATA_LEN], kl_mpu_raw_t *out);

/* LSB per unit; 0 for an invalid full-scale code. */
float kl_mpu_gyro_lsb_per_dps(kl_gyro_fs_t fs);
float kl_mpu_accel_lsb_per_g(kl_accel_fs_t fs);

float kl_mpu_accel_g(int16_t raw, kl_accel_fs_t fs);
float kl_mpu_gyro_dps(int16_t raw, kl_gyro_fs_t fs);
float kl_mpu_temp_c(int16_t raw); /* raw / 333.87 + 21 */
float kl_ak8963_ut(int16_t raw);  /* 0.15 µT per count, 16-bit mode */

/* Abstract register bus.  Each returns 0 on success, nonzero on a bus error. */
typedef struct {
    void *ctx;
    int (*read)(void *ctx, uint8_t reg, uint8_t *buf, size_t n);
    int (*write)(void *ctx, uint8_t reg, uint8_t value);
    void (*delay_ms)(void *ctx, uint32_t ms); /* may be NULL */
} kl_bus_t;

typedef struct {
    kl_gyro_fs_t gyro_fs;
    kl_accel_fs_t accel_fs;
    uint8_t dlpf_cfg;   /* CONFIG DLPF_CFG 1..6 (1 kHz internal rate) */
    uint8_t smplrt_div; /* sample rate = 1 kHz / (1 + div) */
    int fsync;          /* 1: EXT_SYNC_SET = 1 (FSYNC into TEMP_OUT_L bit 0) */
} kl_mpu_config_t;

/* Driver error codes (negative; 0 = ok). */
#define KL_MPU_OK 0
#define KL_MPU_ERR_BUS (-1)
#define KL_MPU_ERR_WHO_AM_I (-2)
#define KL_MPU_ERR_ARG (-3)

/* 1 kHz sampling, ±2000 dps, ±16 g, DLPF 1 (184 Hz gyro), FSYNC latched. */
void kl_mpu_default_config(kl_mpu_config_t *cfg);

/* Check WHO_AM_I, reset, select clock, apply cfg.  Returns KL_MPU_* . */
int kl_mpu_init(const kl_bus_t *bus, const kl_mpu_config_t *cfg);
/* Burst-read the 14 data bytes. */
int kl_mpu_read_data(const kl_bus_t *bus, uint8_t data[KL_MPU_DATA_LEN]);

#endif
