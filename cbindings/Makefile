# Builds and runs the C example against the committed header and the built libmab.so, checks
# that the header compiles as C11 and C++17, and runs the example under valgrind.
#
#   make            build libmab (cargo) and the example
#   make run        run it on a real CMU take
#   make valgrind   run it under valgrind: no errors, no leaks
#   make header-check
#   make check      all of the above
#
# Variables: PROFILE (cargo profile, default test-release), CARGO_TARGET_DIR (default
# ../target), MAB_DATA (the shared data, default ../../shared/data), TAKE.

PROFILE ?= test-release
CARGO_TARGET_DIR ?= $(abspath ../target)
MAB_DATA ?= $(abspath ../../shared/data)
TAKE ?= $(MAB_DATA)/cmu/subjects/02/02_01.amc
LIBDIR := $(CARGO_TARGET_DIR)/$(PROFILE)
CC ?= cc
CXX ?= c++
CFLAGS := -std=c11 -Wall -Wextra -Werror -pedantic -O1 -g
CXXFLAGS := -std=c++17 -Wall -Wextra -Werror -pedantic
BUILD := build

.PHONY: all lib run valgrind header-check check clean

all: $(BUILD)/example

lib:
	cd .. && CARGO_TARGET_DIR=$(CARGO_TARGET_DIR) cargo build --profile $(PROFILE) -p mab-ffi

$(BUILD)/example: example.c mab.h lib
	mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -I. example.c -o $@ -L$(LIBDIR) -lmab -Wl,-rpath,$(LIBDIR)

run: $(BUILD)/example
	$(BUILD)/example $(TAKE)

valgrind: $(BUILD)/example
	valgrind --quiet --error-exitcode=1 --leak-check=full --suppressions=valgrind.supp --show-leak-kinds=definite,indirect,possible \
		--errors-for-leak-kinds=definite,indirect,possible $(BUILD)/example $(TAKE)

# The header on its own, as C11 and as C++17, with every warning an error.
header-check:
	mkdir -p $(BUILD)
	printf '#include "mab.h"\nint main(void) { return (int)mab_abi_version() - MAB_ABI_VERSION; }\n' > $(BUILD)/header_c.c
	$(CC) -std=c11 -Wall -Wextra -Werror -pedantic -I. -fsyntax-only $(BUILD)/header_c.c
	printf '#include "mab.h"\nint main() { mab_status s = MAB_STATUS_OK; return static_cast<int>(s); }\n' > $(BUILD)/header_cpp.cpp
	$(CXX) $(CXXFLAGS) -I. -fsyntax-only $(BUILD)/header_cpp.cpp

check: header-check run valgrind

clean:
	rm -rf $(BUILD)
