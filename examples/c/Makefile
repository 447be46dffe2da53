# Builds and runs the C example against the static library:
#   make -C examples/c run
# With the default LIBDIR it first builds the library (a no-op when it is fresh):
#   cargo rustc --release --lib --features capi --crate-type staticlib,cdylib
# CC, CFLAGS and LDFLAGS are overridable (CI adds -fsanitize=address,undefined to both); LIBDIR picks another
# build of the library (e.g. ../../target/aarch64-unknown-linux-gnu/release); RUNNER runs the program (e.g.
# "qemu-aarch64 -L /usr/aarch64-linux-gnu") and ARGS are its arguments (MAP WEIGHTS TRACKS PRINT_AT_MS MAX_FRAMES THREADS).
ROOT    := ../..
LIBDIR  ?= $(ROOT)/target/release
CC      ?= cc
CFLAGS  ?= -O2 -g
LDFLAGS ?=
WARN    := -std=c11 -Wall -Wextra -Werror -pedantic
# What the Rust standard library needs from the system (`cargo rustc --release --features capi -- --print
# native-static-libs` lists it for a target).
SYSLIBS := -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc
BUILD   := build
RUNNER  ?=
ARGS    ?=

run: $(BUILD)/demo_c
	$(RUNNER) ./$(BUILD)/demo_c $(ARGS)

$(BUILD)/demo_c: main.c demo_tracks.c demo_tracks.h $(ROOT)/src/capi/trajgraph.h $(LIBDIR)/libtrajgraph.a
	mkdir -p $(BUILD)
	$(CC) $(WARN) $(CFLAGS) -I$(ROOT)/src/capi -I. main.c demo_tracks.c $(LIBDIR)/libtrajgraph.a $(LDFLAGS) $(SYSLIBS) -o $@

clean:
	rm -rf $(BUILD)

include $(ROOT)/examples/capi-lib.mk

.PHONY: run clean FORCE
