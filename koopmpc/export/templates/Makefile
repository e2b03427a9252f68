# Build the exported koopmpc controller: a static library libkmpc.a, the example loop and kmpc_replay
# (recorded measurements through the library: its commands and step times, docs/embedded.md).
#   make                  double precision
#   make FLOAT=1          single precision (kmpc_real = float)
#   make NATIVE=1         for this machine's own instruction set (-march=native: not portable)
#   make CPPFLAGS=-DKOOPMPC_NO_DISPATCH   without the AVX2/FMA copy of the step (x86-64, GCC >= 11, glibc:
#                         the default build holds one, which the loader picks on processors that have AVX2)
#   make CFLAGS="-std=c99 -O3 -ffp-contract=fast -mcpu=cortex-a72"   e.g. for a Raspberry Pi 4
# -O3: GCC vectorises the matrix-vector loops only from -O3 (at -O2 the step is about 1.8x slower);
# -ffp-contract=fast: fused multiply-adds where the target has them (aarch64), rounding within an ulp
CC ?= cc
CFLAGS ?= -std=c99 -O3 -ffp-contract=fast -Wall -Wextra
ifeq ($(NATIVE),1)
CFLAGS += -march=native
endif
ifeq ($(FLOAT),1)
CPPFLAGS += -DKOOPMPC_FLOAT
endif
OBJ = kmpc.o kqp.o kbox.o kmpc_data.o

all: libkmpc.a example_loop kmpc_replay

libkmpc.a: $(OBJ)
	$(AR) rcs $@ $(OBJ)

%.o: %.c kmpc.h kqp.h kbox.h kmpc_data.h
	$(CC) $(CPPFLAGS) $(CFLAGS) -c $< -o $@

example_loop: example_loop.c libkmpc.a
	$(CC) $(CPPFLAGS) $(CFLAGS) example_loop.c libkmpc.a -lm -o $@

kmpc_replay: kmpc_replay.c kmpc_bench.c kmpc_bench.h libkmpc.a
	$(CC) $(CPPFLAGS) $(CFLAGS) kmpc_replay.c kmpc_bench.c libkmpc.a -lm -o $@

clean:
	rm -f $(OBJ) libkmpc.a example_loop kmpc_replay

.PHONY: all clean
