# The C ABI library for the examples' Makefiles (included after ROOT and LIBDIR are set): when LIBDIR is this
# checkout's release build, `make` rebuilds it first (cargo decides whether anything changed); another LIBDIR is
# built by its caller.
ifeq ($(LIBDIR),$(ROOT)/target/release)
$(LIBDIR)/libtrajgraph.a: FORCE
	cd $(ROOT) && cargo rustc --release --lib --features capi --crate-type staticlib,cdylib
FORCE:
endif
