#include "mpu9250.h"

static int16_t be16(const uint8_t *p)
{
    return (int16_t)(uint16_t)(((uint16_t)p[0] << 8) | p[1]);
}

void kl_mpu_unpack(const uint8_t data[KL_MPU_DATA_LEN], kl_mpu_raw_t *out)
{
    int i;
    for (i = 0; i < 3; ++i) {
        out->accel[i] = be16(data + 2 * i);
        out->gyro[i] = be16(data + 8 + 2 * i);
    }
    out->temp = be16(data + 6);
    out->fsync = (uint8_t)(data[7] & 1u); /* TEMP_OUT_L is register 0x42 = byte 7 */
}

float kl_mpu_gyro_lsb_per_dps(kl_gyro_fs_t fs)
{
    switch (fs) {
    case KL_GYRO_250DPS: return 131.0f;
    case KL_GYRO_500DPS: return 65.5f;
    case KL_GYRO_1000DPS: return 32.8f;
    case KL_GYRO_2000DPS: return 16.4f;
    default: return 0.0f;
    }
}

float kl_mpu_accel_lsb_per_g(kl_accel_fs_t fs)
{
    switch (fs) {
    case KL_ACCEL_2G: return 16384.0f;
    case KL_ACCEL_4G: return 8192.0f;
    case KL_ACCEL_8G: return 4096.0f;
    case KL_ACCEL_16G: return 2048.0f;
    default: return 0.0f;
    }
}

float kl_mpu_accel_g(int16_t raw, kl_accel_fs_t fs)
{
    float lsb = kl_mpu_accel_lsb_per_g(fs);
    return lsb > 0.0f ? (float)raw / lsb : 0.0f;
}

float kl_mpu_gyro_dps(int16_t raw, kl_gyro_fs_t fs)
{
    float lsb = kl_mpu_gyro_lsb_per_dps(fs);
    return lsb > 0.0f ? (float)raw / lsb : 0.0f;
}

float kl_mpu_temp_c(int16_t raw)
{
    return (float)raw / 333.87f + 21.0f;
}

float kl_ak8963_ut(int16_t raw)
{
    return (float)raw * KL_AK8963_UT_PER_COUNT;
}

void kl_mpu_default_config(kl_mpu_config_t *cfg)
{
    cfg->gyro_fs = KL_GYRO_2000DPS;
    cfg->accel_fs = KL_ACCEL_16G;
    cfg->dlpf_cfg = 1;
    cfg->smplrt_div = 0;
    cfg->fsync = 1;
}

static void delay(const kl_bus_t *bus, uint32_t ms)
{
    if (bus->delay_ms != 0) {
        bus->delay_ms(bus->ctx, ms);
    }
}

int kl_mpu_init(const kl_bus_t *bus, const kl_mpu_config_t *cfg)
{
    uint8_t who = 0;
    uint8_t config;
    if (bus == 0 || bus->read == 0 || bus->write == 0 || cfg == 0 ||
        (unsigned)cfg->gyro_fs > 3u || (unsigned)cfg->accel_fs > 3u || cfg->dlpf_cfg > 7u) {
        return KL_MPU_ERR_ARG;
    }
    if (bus->read(bus->ctx, KL_MPU_WHO_AM_I, &who, 1) != 0) {
        return KL_MPU_ERR_BUS;
    }
    if (who != KL_MPU_WHO_AM_I_VALUE) {
        return KL_MPU_ERR_WHO_AM_I;
    }
    if (bus->write(bus->ctx, KL_MPU_PWR_MGMT_1, KL_MPU_PWR1_RESET) != 0) {
        return KL_MPU_ERR_BUS;
    }
    delay(bus, 100);
    config = (uint8_t)(cfg->dlpf_cfg & 0x07u);
    if (cfg->fsync) {
        config = (uint8_t)(config | (KL_MPU_EXT_SYNC_TEMP_OUT_L << KL_MPU_CONFIG_EXT_SYNC_SHIFT));
    }
    if (bus->write(bus->ctx, KL_MPU_PWR_MGMT_1, KL_MPU_PWR1_CLKSEL_AUTO) != 0 ||
        bus->write(bus->ctx, KL_MPU_PWR_MGMT_2, 0x00u) != 0 ||
        bus->write(bus->ctx, KL_MPU_CONFIG, config) != 0 ||
        bus->write(bus->ctx, KL_MPU_SMPLRT_DIV, cfg->smplrt_div) != 0 ||
        bus->write(bus->ctx, KL_MPU_GYRO_CONFIG, (uint8_t)((unsigned)cfg->gyro_fs << KL_MPU_FS_SHIFT)) != 0 ||
        bus->write(bus->ctx, KL_MPU_ACCEL_CONFIG, (uint8_t)((unsigned)cfg->accel_fs << KL_MPU_FS_SHIFT)) != 0) {
        return KL_MPU_ERR_BUS;
    }
    delay(bus, 10);
    return KL_MPU_OK;
}

int kl_mpu_read_data(const kl_bus_t *bus, uint8_t data[KL_MPU_DATA_LEN])
{
    if (bus == 0 || bus->read == 0 || data == 0) {
        return KL_MPU_ERR_ARG;
    }
    return bus->read(bus->ctx, KL_MPU_ACCEL_XOUT_H, data, KL_MPU_DATA_LEN) == 0 ? KL_MPU_OK
                                                                               : KL_MPU_ERR_BUS;
}
