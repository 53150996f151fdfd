/* crc16.h - CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout).
 * Known answer: "123456789" -> 0x29B1 (same as Python binascii.crc_hqx(data, 0xFFFF)). */
#ifndef KL_CRC16_H
#define KL_CRC16_H

#include <stddef.h>
#include <stdint.h>

#define KL_CRC16_INIT 0xFFFFu

/* Continue a CRC over n bytes; start with crc = KL_CRC16_INIT. */
uint16_t kl_crc16_update(uint16_t crc, const uint8_t *data, size_t n);

/* CRC of one buffer from KL_CRC16_INIT. */
uint16_t kl_crc16(const uint8_t *data, size_t n);

#endif
