// Bindings of the compiled reference shaping (shaping.hpp): filled in by the shaping port.
#include <nanobind/nanobind.h>

namespace nb = nanobind;

void bind_shaping(nb::module_ &m) { (void)m; }
