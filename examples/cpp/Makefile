# Builds and runs the C++ example (RAII wrapper src/capi/trajgraph.hpp) against the static library:
#   cargo build --release --features capi && make -C examples/cpp run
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

.PHONY: run clean
