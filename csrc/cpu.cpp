// What the CPU can run, asked before a core is loaded (_core.py): this module is built for
// the baseline, and a core built for more would stop at its first instruction beyond it.
#include <pybind11/pybind11.h>

namespace {

// x86-64-v3 with the OS saving the AVX registers (libgcc's and compiler-rt's "avx" test
// that too). Its features one by one: not every compiler that builds this knows the level's
// name. LZCNT and MOVBE, the level's other two, come with these on every CPU that has them.
bool x86_64_v3() {
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx") && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
           __builtin_cpu_supports("bmi") && __builtin_cpu_supports("bmi2") && __builtin_cpu_supports("f16c");
#else
    return false;
#endif
}

}  // namespace

PYBIND11_MODULE(_cpu, mod) {
    mod.doc() = "What the CPU can run (coherent_lightcuts._core picks its build by it).";
    mod.def("x86_64_v3", &x86_64_v3, "True where the CPU (and its OS) runs code built for x86-64-v3.");
}
