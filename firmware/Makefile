# kinelab firmware: portable core, host unit tests, host packet tool, MCU compile check.
#   make -C firmware test   build + run the host unit tests
#   make -C firmware tools  build build/host/packet_tool
#   make -C firmware arm    compile the core for Cortex-M7 (skipped without arm-none-eabi-gcc)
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

.PHONY: all lib tools test arm clean sim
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

clean:
	rm -rf $(BUILD)
