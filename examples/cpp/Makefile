# Builds and runs the C++ example (RAII wrapper src/capi/trajgraph.hpp) against the static library:
#   make -C examples/cpp run
# With the default LIBDIR it first builds the library (a no-op when it is fresh):
#   cargo rustc --release --lib --features capi --crate-type staticlib,cdylib
# CXX, CC, CXXFLAGS, CFLAGS and LDFLAGS are overridable (sanitizers); LIBDIR picks another build of the library.
ROOT     := ../..
LIBDIR   ?= $(ROOT)/target/release
CXX      ?= c++
CC       ?= cc
CXXFLAGS ?= -O2 -g
CFLAGS   ?= -O2 -g
LDFLAGS  ?=
SYSLIBS  := -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc
BUILD    := build
INC      := -I$(ROOT)/src/capi -I$(ROOT)/examples/c

run: $(BUILD)/demo_cpp
	./$(BUILD)/demo_cpp

$(BUILD)/demo_tracks.o: $(ROOT)/examples/c/demo_tracks.c $(ROOT)/examples/c/demo_tracks.h $(ROOT)/src/capi/trajgraph.h
	mkdir -p $(BUILD)
	$(CC) -std=c11 -Wall -Wextra -Werror $(CFLAGS) $(INC) -c $< -o $@

$(BUILD)/demo_cpp: main.cpp $(BUILD)/demo_tracks.o $(ROOT)/src/capi/trajgraph.hpp $(LIBDIR)/libtrajgraph.a
	$(CXX) -std=c++17 -Wall -Wextra -Werror -pedantic $(CXXFLAGS) $(INC) main.cpp $(BUILD)/demo_tracks.o \
		$(LIBDIR)/libtrajgraph.a $(LDFLAGS) $(SYSLIBS) -o $@

clean:
	rm -rf $(BUILD)

include $(ROOT)/examples/capi-lib.mk

.PHONY: run clean FORCE
