// Where the core's time goes, cheaply. The per-point engine fuses shading, bounds and its
// heap work in one loop a point, too fine-grained for a clock read around each part (a read
// costs about as much as a shading evaluation). So the engines time their calls with the
// steady clock, and a sample of the point visits (one in kSampleEvery) is timed part by part
// with the processor's time-stamp counter; the calls' time is split in the sampled
// proportions. The split is an estimate (a few per cent); images never depend on it.
#pragma once
#include <chrono>
#include <cstdint>

#if defined(__x86_64__) || defined(__i386__)
#include <x86intrin.h>
#endif

namespace clc {

using Clock = std::chrono::steady_clock;
inline double seconds_since(Clock::time_point t0) {
    return std::chrono::duration<double>(Clock::now() - t0).count();
}

// A cheap, monotonic tick count (its unit is irrelevant: only ratios are used).
inline uint64_t ticks() {
#if defined(__x86_64__) || defined(__i386__)
    return __rdtsc();
#else
    return static_cast<uint64_t>(Clock::now().time_since_epoch().count());
#endif
}

// Ticks of the sampled visits, by part.
struct SampledSplit {
    static constexpr uint32_t kSampleEvery = 16;
    uint64_t total = 0, shading = 0, bounds = 0;
    uint64_t read_cost = 0;   // ticks of one ticks() call, subtracted from every interval
    uint32_t visits = 0;

    SampledSplit() {
        const uint64_t t0 = ticks();
        for (int k = 0; k < 15; ++k) (void)ticks();
        read_cost = (ticks() - t0) / 16;
    }
    bool sample() { return ++visits % kSampleEvery == 0; }
    uint64_t since(uint64_t t0) const {
        const uint64_t d = ticks() - t0;
        return d > read_cost ? d - read_cost : 0;
    }
    // Shares of the sampled time in shading and in bounds (0 when nothing was sampled).
    double shading_share() const { return total ? static_cast<double>(shading) / total : 0.0; }
    double bounds_share() const { return total ? static_cast<double>(bounds) / total : 0.0; }
};

}  // namespace clc
