/* Arduino.h - minimal host stand-in for the Teensyduino API used by teensy/kinelab_sync.
 *
 * NOT PJRC's core: only what the sketch touches (micros, pins, interrupts, IntervalTimer,
 * USB Serial), declared with the same names and shapes so that the sketch compiles for the
 * host (g++) and, as a syntax/codegen check, for Cortex-M7 (arm-none-eabi-g++).  The host
 * definitions (arduino_stub.cpp) add a controllable clock, pin log and serial queues that the
 * harness (harness.cpp) drives; the stub_* API below is for the harness only.
 */
#ifndef KL_ARDUINO_STUB_H
#define KL_ARDUINO_STUB_H

#include <stddef.h>
#include <stdint.h>

#define KL_ARDUINO_STUB 1

#define HIGH 1
#define LOW 0
#define INPUT 0
#define OUTPUT 1
#define INPUT_PULLUP 2

uint32_t micros(void);
uint32_t millis(void);
void delay(uint32_t ms);
void delayMicroseconds(uint32_t us);
void pinMode(uint8_t pin, uint8_t mode);
void digitalWrite(uint8_t pin, uint8_t value);
void digitalWriteFast(uint8_t pin, uint8_t value);

/* Teensy: __disable_irq() / __enable_irq(); here a compiler barrier. */
#define noInterrupts() __asm__ __volatile__("" ::: "memory")
#define interrupts() __asm__ __volatile__("" ::: "memory")

/* IntervalTimer (Teensy PIT): periodic callback, first call one period after begin(). */
class IntervalTimer {
public:
    IntervalTimer();
    bool begin(void (*funct)(), unsigned int microseconds) { return start(funct, (double)microseconds); }
    bool begin(void (*funct)(), int microseconds) { return start(funct, (double)microseconds); }
    bool begin(void (*funct)(), unsigned long microseconds) { return start(funct, (double)microseconds); }
    bool begin(void (*funct)(), long microseconds) { return start(funct, (double)microseconds); }
    bool begin(void (*funct)(), float microseconds) { return start(funct, (double)microseconds); }
    bool begin(void (*funct)(), double microseconds) { return start(funct, microseconds); }
    void end();
    void priority(uint8_t n) { prio_ = n; }

    /* stub only */
    bool stub_active() const { return active_; }
    double stub_due() const { return due_; }
    void stub_fire();

private:
    bool start(void (*funct)(), double us);
    void (*funct_)();
    double period_, due_;
    bool active_;
    uint8_t prio_;
};

/* USB serial (Teensy usb_serial_class subset). */
class usb_serial_class {
public:
    void begin(long) {}
    int available();
    int read();
    int availableForWrite();
    size_t write(uint8_t b) { return write(&b, 1); }
    size_t write(const uint8_t *buf, size_t n);
    void send_now() {}
    void flush() {}
    operator bool() { return true; }
};
extern usb_serial_class Serial;

/* ---- harness control (host only) ---- */
uint64_t stub_now(void);            /* true time, µs; micros() returns its low 32 bits */
void stub_set_now(uint64_t t);
void stub_serial_push(const uint8_t *buf, size_t n); /* bytes "from the host" */
size_t stub_serial_take(uint8_t *buf, size_t cap);   /* bytes written by the sketch */
void stub_set_write_room(int n);                     /* availableForWrite() value */
uint8_t stub_pin(uint8_t pin);
uint8_t stub_pin_mode(uint8_t pin);
extern void (*stub_on_pin_write)(uint8_t pin, uint8_t value);
/* Fire every timer due at or before the current time (in due order), clock set to each due. */
void stub_run_due_timers(void);
/* Earliest due time of an active timer, or a huge value. */
double stub_next_timer_due(void);

#endif
