/* SPI.h - minimal host stand-in for Teensyduino's SPI library (see Arduino.h). */
#ifndef KL_SPI_STUB_H
#define KL_SPI_STUB_H

#include "Arduino.h"

#define MSBFIRST 1
#define LSBFIRST 0
#define SPI_MODE0 0x00
#define SPI_MODE1 0x04
#define SPI_MODE2 0x08
#define SPI_MODE3 0x0C

class SPISettings {
public:
    SPISettings(uint32_t clock, uint8_t bitOrder, uint8_t dataMode)
        : clock_(clock), order_(bitOrder), mode_(dataMode) {}
    SPISettings() : clock_(4000000), order_(MSBFIRST), mode_(SPI_MODE0) {}
    uint32_t clock_;
    uint8_t order_, mode_;
};

class SPIClass {
public:
    void begin();
    void beginTransaction(SPISettings settings);
    uint8_t transfer(uint8_t data);
    void endTransaction();
};
extern SPIClass SPI;

/* harness: the device on the bus; called per byte with the current settings. */
extern uint8_t (*stub_spi_device)(uint8_t out, const SPISettings &settings);

#endif
