// teleop's compiled hot path, the module teleop.ik.kernel._kernel: the whole controller tick, every IK step
// method and the offline solve on Pinocchio's own algorithms (header-only), with preallocated buffers. The numpy
// code in teleop/ik and teleop/control is the readable reference; tests/test_kernel.py holds the two together.
//
// Laid out as Pinocchio is: the algorithms in headers (common.hpp, stepper.hpp, robot.hpp, controller.hpp,
// solver.hpp, sim_arm.hpp, pipeline.hpp, loop.hpp, shaping.hpp), their Python bindings one file per area (bind_*.cpp,
// shaping_bind.cpp, frames.cpp), and this file, which only calls the bind functions. CMakeLists.txt compiles the
// Pinocchio files as one unity translation unit (this file first: it defines numpy's API table).
#define TELEOP_KERNEL_IMPORT_ARRAY
#include "common.hpp"

void bind_shaping(nb::module_ &m);     // shaping_bind.cpp: the reference shaping (shaping.hpp)
void bind_frames(nb::module_ &m);      // frames.cpp: the MCAP sink's chunk records
void bind_step(nb::module_ &m);        // bind_step.cpp: the step methods (stepper.hpp)
void bind_robot(nb::module_ &m);       // bind_robot.cpp: the robot and its tasks (robot.hpp)
void bind_controller(nb::module_ &m);  // bind_controller.cpp: the controller tick (controller.hpp)
void bind_pipeline(nb::module_ &m);    // bind_pipeline.cpp: the whole chain and its log rows (pipeline.hpp)
void bind_solver(nb::module_ &m);      // bind_solver.cpp: the offline solve (solver.hpp)
void bind_loop(nb::module_ &m);        // bind_loop.cpp: the native loop thread (loop.hpp)

NB_MODULE(_kernel, m) {
  if (_import_array() < 0) throw nb::python_error();
  bind_shaping(m);
  bind_frames(m);
  m.doc() = "teleop's compiled tick and IK (C++ on Pinocchio); teleop/ik and teleop/control hold the numpy reference";
  bind_step(m);
  bind_robot(m);
  bind_controller(m);
  bind_pipeline(m);
  bind_solver(m);
  bind_loop(m);
}
