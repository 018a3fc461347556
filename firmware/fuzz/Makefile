# libFuzzer targets of the relay firmware, with ASan and UBSan (firmware/fuzz/README.md).
# make -C firmware/fuzz            builds firmware/build/fuzz/fuzz_{unpack,init,step}
# Run them with `make fuzz` from the repo root (firmware/fuzz/run.py: seeds, runs, the summary).
# clang and its runtimes (libFuzzer, the sanitizers) are Debian's clang-14 and libclang-rt-14-dev.
FUZZ_CC  ?= clang-14
BUILD    := ../build/fuzz
TARGETS  := unpack init step
SAN      := -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all \
            -fsanitize-coverage-ignorelist=coverage_ignore.txt -fsanitize-ignorelist=ubsan_ignore.txt
CFLAGS   := -std=c99 -Wall -Wextra -Werror -g -O2 -ffp-contract=off $(SAN)
CPPFLAGS := -I../include -I../gen -I../src -I$(BUILD)
FW_SRCS  := $(wildcard ../src/*.c) $(wildcard ../gen/*.c)
FW_HDRS  := $(wildcard ../include/*.h) $(wildcard ../src/*.h) $(wildcard ../gen/*.h) fuzz_common.h coverage_ignore.txt ubsan_ignore.txt

.PHONY: all clean

all: $(addprefix $(BUILD)/fuzz_,$(TARGETS))

# every generated unpacker, as X(name, NAME) lines, from the generated header
$(BUILD)/unpackers.inc: ../gen/rfw_can.h | $(BUILD)
	sed -n 's/^int rfw_can_\([a-z0-9_]*\)_unpack($$/X(\1, \U\1)/p' $< > $@.tmp
	test -s $@.tmp
	mv $@.tmp $@

$(BUILD)/fuzz_unpack: $(BUILD)/unpackers.inc

$(BUILD)/fuzz_%: fuzz_%.c $(FW_SRCS) $(FW_HDRS) | $(BUILD)
	$(FUZZ_CC) $(CPPFLAGS) $(CFLAGS) $< $(FW_SRCS) -lm -o $@

$(BUILD):
	mkdir -p $(BUILD)

clean:
	rm -rf $(BUILD)
