# kinelab firmware: portable core, host unit tests, host packet tool, MCU compile check.
#   make -C firmware test   build + run the host unit tests
#   make -C firmware tools  build build/host/packet_tool
#   make -C firmware arm    compile the core for Cortex-M7 (skipped without arm-none-eabi-gcc)
#   make -C firmware sketch-host   Teensy sketch + core + tests/arduino_stub -> build/host/sketch_harness
#   make -C firmware sketch-arm    compile the sketch (against the stub headers) for Cortex-M7 / M4
#   make -C firmware sketch-dist   flat Arduino sketch folder build/sketch/kinelab_sync (.ino + core)
CC ?= cc
AR ?= ar
ARM_CC ?= arm-none-eabi-gcc
ARM_AR ?= arm-none-eabi-ar
WARN := -std=c99 -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wstrict-prototypes -Werror
CFLAGS_HOST ?= -O2 -g $(WARN)
ARM_FLAGS := -mcpu=cortex-m7 -mthumb -mfloat-abi=hard -mfpu=fpv5-d16 -Os -ffreestanding \
             -ffunction-sections -fdata-sections $(WARN)

BUILD := build
HOST := $(BUILD)/host
ARMB := $(BUILD)/arm
CORE_SRC := $(wildcard core/*.c)
CORE_HDR := $(wildcard core/*.h)
HOST_OBJ := $(patsubst core/%.c,$(HOST)/%.o,$(CORE_SRC))
ARM_OBJ := $(patsubst core/%.c,$(ARMB)/%.o,$(CORE_SRC))

.PHONY: all lib tools test arm clean sim sketch-host sketch-arm sketch-dist
all: lib tools $(HOST)/test_core

lib: $(HOST)/libklcore.a
tools: $(HOST)/packet_tool

$(HOST) $(ARMB):
	mkdir -p $@

$(HOST)/%.o: core/%.c $(CORE_HDR) | $(HOST)
	$(CC) $(CFLAGS_HOST) -Icore -c $< -o $@

$(HOST)/libklcore.a: $(HOST_OBJ)
	$(AR) rcs $@ $^

$(HOST)/test_core: tests/test_core.c $(HOST)/libklcore.a $(CORE_HDR)
	$(CC) $(CFLAGS_HOST) -Icore $< $(HOST)/libklcore.a -lm -o $@

$(HOST)/packet_tool: tools/packet_tool.c $(HOST)/libklcore.a $(CORE_HDR)
	$(CC) $(CFLAGS_HOST) -Icore $< $(HOST)/libklcore.a -o $@

# Pseudo-terminal simulator of the board (sim/): prints its slave path, serves the device.
SIM_SRC := sim/device.c sim/pty_main.c
SIM_OBJ := $(patsubst sim/%.c,$(HOST)/sim_%.o,$(SIM_SRC))
sim: $(HOST)/kl_pty_sim

$(HOST)/sim_%.o: sim/%.c sim/device.h $(CORE_HDR) | $(HOST)
	$(CC) $(CFLAGS_HOST) -Icore -Isim -c $< -o $@

$(HOST)/kl_pty_sim: $(SIM_OBJ) $(HOST)/libklcore.a
	$(CC) $(CFLAGS_HOST) $(SIM_OBJ) $(HOST)/libklcore.a -o $@

test: $(HOST)/test_core $(HOST)/packet_tool
	./$(HOST)/test_core

arm:
	@if command -v $(ARM_CC) >/dev/null 2>&1; then \
	  $(MAKE) --no-print-directory $(ARMB)/libklcore.a; \
	else \
	  echo "SKIP arm: $(ARM_CC) not found"; \
	fi

$(ARMB)/%.o: core/%.c $(CORE_HDR) | $(ARMB)
	$(ARM_CC) $(ARM_FLAGS) -Icore -c $< -o $@

$(ARMB)/libklcore.a: $(ARM_OBJ)
	$(ARM_AR) rcs $@ $^
	@echo "ARM OK: $@"

# --- Teensy sketch (teensy/kinelab_sync) -----------------------------------------------------
# PJRC's Teensy core cannot be obtained here: the sketch is compiled as C++ against a minimal
# stand-in of the Arduino/Teensy API (tests/arduino_stub), run on the host by a harness, and
# compiled (objects only, nothing to link against) for the MCUs.
CXX ?= g++
ARM_CXX ?= arm-none-eabi-g++
SKETCH := teensy/kinelab_sync/kinelab_sync.ino
STUB := tests/arduino_stub
STUB_HDR := $(STUB)/Arduino.h $(STUB)/SPI.h
SKETCH_WARN := -Wall -Wextra -Wshadow -Werror
SKETCH_CXXFLAGS := -std=gnu++14 -O2 -g -fno-exceptions -fno-rtti $(SKETCH_WARN)
ARM_M7 := -mcpu=cortex-m7 -mthumb -mfloat-abi=hard -mfpu=fpv5-d16
ARM_M4 := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16
ARM_SKETCH_FLAGS := -std=gnu++14 -Os -fno-exceptions -fno-rtti -ffunction-sections \
                    -fdata-sections $(SKETCH_WARN)
DIST := $(BUILD)/sketch/kinelab_sync

sketch-host: $(HOST)/sketch_harness $(HOST)/sim_harness

$(HOST)/sketch_ino.o: $(SKETCH) $(CORE_HDR) $(STUB_HDR) | $(HOST)
	$(CXX) $(SKETCH_CXXFLAGS) -I$(STUB) -Icore -x c++ -c $< -o $@

$(HOST)/stub_%.o: $(STUB)/%.cpp $(STUB_HDR) | $(HOST)
	$(CXX) $(SKETCH_CXXFLAGS) -I$(STUB) -c $< -o $@

$(HOST)/sketch_harness: $(HOST)/sketch_ino.o $(HOST)/stub_arduino_stub.o $(HOST)/stub_harness.o \
                        $(HOST)/libklcore.a
	$(CXX) $(SKETCH_CXXFLAGS) $^ -o $@

# the simulator behind the same command language (tests compare sketch and simulator replies)
$(HOST)/sim_harness: $(STUB)/sim_harness.c $(HOST)/sim_device.o $(HOST)/libklcore.a
	$(CC) $(CFLAGS_HOST) -Icore -Isim $^ -o $@

sketch-arm:
	@if command -v $(ARM_CXX) >/dev/null 2>&1 && command -v $(ARM_CC) >/dev/null 2>&1; then \
	  $(MAKE) --no-print-directory $(ARMB)/libklcore.a $(ARMB)/kinelab_sync_t41.o \
	    $(ARMB)/kinelab_sync_t40.o $(ARMB)/kinelab_sync_t36.o && echo "SKETCH ARM OK"; \
	else \
	  echo "SKIP sketch-arm: $(ARM_CXX) not found"; \
	fi

$(ARMB)/kinelab_sync_t41.o: $(SKETCH) $(CORE_HDR) $(STUB_HDR) | $(ARMB)
	$(ARM_CXX) $(ARM_M7) $(ARM_SKETCH_FLAGS) -DARDUINO_TEENSY41 -I$(STUB) -Icore -x c++ -c $< -o $@
$(ARMB)/kinelab_sync_t40.o: $(SKETCH) $(CORE_HDR) $(STUB_HDR) | $(ARMB)
	$(ARM_CXX) $(ARM_M7) $(ARM_SKETCH_FLAGS) -DARDUINO_TEENSY40 -I$(STUB) -Icore -x c++ -c $< -o $@
$(ARMB)/kinelab_sync_t36.o: $(SKETCH) $(CORE_HDR) $(STUB_HDR) | $(ARMB)
	$(ARM_CXX) $(ARM_M4) $(ARM_SKETCH_FLAGS) -DARDUINO_TEENSY36 -I$(STUB) -Icore -x c++ -c $< -o $@

# Flat sketch folder for Arduino IDE / arduino-cli + Teensyduino: the .ino with the core's
# .c/.h beside it (Arduino compiles every .c in the sketch folder).  The syntax check proves
# the includes resolve from that folder alone (no -Icore).
sketch-dist:
	rm -rf $(DIST)
	mkdir -p $(DIST)
	cp $(SKETCH) $(CORE_SRC) $(CORE_HDR) $(DIST)/
	$(CXX) $(SKETCH_CXXFLAGS) -I$(STUB) -x c++ -fsyntax-only $(DIST)/kinelab_sync.ino
	@echo "SKETCH DIST OK: $(DIST)  (arduino-cli compile --fqbn teensy:avr:teensy41 $(DIST))"

clean:
	rm -rf $(BUILD)
