// The kernel's common ground: the includes, the Eigen and numpy-array types, the constants and the array helpers
// that every algorithm header (stepper, robot, controller, solver, sim_arm, pipeline) and every bind_*.cpp use.
//
// Conventions are those of the Python code (teleop/robot.py, teleop/ik/tasks.py, teleop/ik/methods.py,
// teleop/control/controller.py): J_local is the LOCAL frame Jacobian of the end-effector; the pose task error
// is e = log6(T_ee^-1 T_target) in the end-effector frame with J = Jlog6(M^-1) J_local (de/dq = -J); the
// position task is e = p_target - p_ee in world axes with J = R_ee J_local[:3].
//
// Arrays cross the boundary as float64 C-contiguous numpy arrays and are never converted: a wrong dtype
// or layout is a TypeError, not a silent copy that would swallow an output.
#pragma once

#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

// numpy's C API for the per-tick calls: reading a float64 array's data pointer costs a few checks, where
// nanobind's ndarray caster (kept for everything else) costs about a microsecond per call of the tick.
// One API table for the whole module (PY_ARRAY_UNIQUE_SYMBOL): module.cpp defines it (it includes this header
// first, with TELEOP_KERNEL_IMPORT_ARRAY) and fills it (import_array); every other file only declares it.
#define NPY_NO_DEPRECATED_API NPY_2_0_API_VERSION
#define PY_ARRAY_UNIQUE_SYMBOL teleop_kernel_ARRAY_API
#ifndef TELEOP_KERNEL_IMPORT_ARRAY
#define NO_IMPORT_ARRAY
#endif
#include <numpy/arrayobject.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>

#include <pinocchio/fwd.hpp>  // Pinocchio's configuration before Eigen's (it includes Eigen/Core itself)

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/LU>

#include <algorithm>
#include <cstring>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

namespace nb = nanobind;
namespace pin = pinocchio;

using VecX = Eigen::VectorXd;
using MatX = Eigen::MatrixXd;
using Vec3 = Eigen::Vector3d;
using Vec6 = Eigen::Matrix<double, 6, 1>;
using Mat6 = Eigen::Matrix<double, 6, 6>;
using RowMatX = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

using Arr1 = nb::ndarray<double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Arr2 = nb::ndarray<double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;  // read-only accepted
using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;

static const double INF = std::numeric_limits<double>::infinity();
static const double NaN = std::numeric_limits<double>::quiet_NaN();

// ------------------------------------------------------------------ array helpers
// A 1-d float64 C-contiguous numpy array of n entries: its data; else TypeError (dtype, layout, not an array)
// or ValueError (size, read-only output). Never a conversion copy.
inline double *np_vec(PyObject *o, npy_intp n, const char *what, bool out) {
  if (!PyArray_Check(o)) throw nb::type_error((std::string(what) + ": expected a numpy float64 array").c_str());
  PyArrayObject *a = (PyArrayObject *)o;
  if (PyArray_TYPE(a) != NPY_DOUBLE || PyArray_NDIM(a) != 1 || !PyArray_IS_C_CONTIGUOUS(a) || !PyArray_ISNOTSWAPPED(a))
    throw nb::type_error((std::string(what) + ": expected a 1-d C-contiguous float64 array").c_str());
  if (PyArray_DIM(a, 0) != n)
    throw nb::value_error((std::string(what) + ": expected " + std::to_string(n) + " entries, got " +
                           std::to_string(PyArray_DIM(a, 0))).c_str());
  if (out && !PyArray_ISWRITEABLE(a)) throw nb::value_error((std::string(what) + ": the array is read-only").c_str());
  return (double *)PyArray_DATA(a);
}
inline PyObject *np_new(npy_intp n) {
  PyObject *o = PyArray_SimpleNew(1, &n, NPY_DOUBLE);
  if (!o) throw nb::python_error();
  return o;
}

inline Eigen::Map<VecX> vec(Arr1 &a, Eigen::Index n, const char *what) {
  if ((Eigen::Index)a.shape(0) != n)
    throw nb::value_error((std::string(what) + ": expected " + std::to_string(n) + " entries, got " +
                           std::to_string(a.shape(0))).c_str());
  return Eigen::Map<VecX>(a.data(), n);
}
inline Eigen::Map<const VecX> cvec(const In1 &a, Eigen::Index n, const char *what) {
  if ((Eigen::Index)a.shape(0) != n)
    throw nb::value_error((std::string(what) + ": expected " + std::to_string(n) + " entries, got " +
                           std::to_string(a.shape(0))).c_str());
  return Eigen::Map<const VecX>(a.data(), n);
}
inline Eigen::Map<const RowMatX> cmat(const In2 &a, Eigen::Index r, Eigen::Index c, const char *what) {
  if ((Eigen::Index)a.shape(0) != r || (Eigen::Index)a.shape(1) != c)
    throw nb::value_error((std::string(what) + ": expected shape (" + std::to_string(r) + ", " +
                           std::to_string(c) + "), got (" + std::to_string(a.shape(0)) + ", " +
                           std::to_string(a.shape(1)) + ")").c_str());
  return Eigen::Map<const RowMatX>(a.data(), r, c);
}
inline Eigen::Map<RowMatX> mat(Arr2 &a, Eigen::Index r, Eigen::Index c, const char *what) {
  if ((Eigen::Index)a.shape(0) != r || (Eigen::Index)a.shape(1) != c)
    throw nb::value_error((std::string(what) + ": expected shape (" + std::to_string(r) + ", " +
                           std::to_string(c) + "), got (" + std::to_string(a.shape(0)) + ", " +
                           std::to_string(a.shape(1)) + ")").c_str());
  return Eigen::Map<RowMatX>(a.data(), r, c);
}
