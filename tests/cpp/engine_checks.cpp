// The tile engines (csrc/cut.cpp, csrc/block.cpp) driven without Python, for the checks that
// the binding's own checks hide: each engine must reject answers that do not match the rays
// it issued, and the block engine a tree whose representatives it cannot reuse; and the heap
// (csrc/heap.hpp) must give the largest element first whatever its operations. Built with
// the sanitizers by tests/test_engines_cpp.py, which runs it: one line "ok NAME" or
// "FAIL NAME: why" per check, exit status 1 if any failed.
#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <functional>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "block.hpp"
#include "cut.hpp"
#include "heap.hpp"

using namespace clc;

namespace {

int failures = 0;

void check(const char* name, const std::function<void()>& body) {
    try {
        body();
        std::printf("ok %s\n", name);
    } catch (const std::exception& e) {
        std::printf("FAIL %s: %s\n", name, e.what());
        ++failures;
    }
}

void expect(bool ok, const std::string& why) {
    if (!ok) throw std::runtime_error(why);
}

// Calls f, which must throw std::invalid_argument.
void expect_invalid(const std::function<void()>& f, const std::string& what) {
    try {
        f();
    } catch (const std::invalid_argument&) {
        return;
    }
    throw std::runtime_error(what + " was accepted");
}

// Four diffuse points on z = 0 facing up (pixels of a 2 x 2 block) and three omni VPLs
// above them, in a hand-built tree: leaves 0, 1, 2; node 3 = (0, 1); root 4 = (3, 2).
struct Scene {
    std::vector<float> position{0, 0, 0, 0.3f, 0, 0, 0, 0.3f, 0, 0.3f, 0.3f, 0};
    std::vector<float> up{0, 0, 1, 0, 0, 1, 0, 0, 1, 0, 0, 1};
    std::vector<int32_t> material{0, 0, 0, 0};
    std::vector<int32_t> px{0, 1, 0, 1}, py{0, 0, 1, 1};
    std::vector<float> diffuse{0.5f, 0.4f, 0.3f}, specular{0, 0, 0}, exponent{1};
    std::vector<uint8_t> kind{0, 0, 0};
    std::vector<float> vpl_position{-0.5f, 0.1f, 1, 0.6f, -0.2f, 1.5f, 0.2f, 0.9f, 0.8f};
    std::vector<float> vpl_normal = std::vector<float>(9, 0.f);
    std::vector<float> vpl_intensity{1, 2, 3, 3, 1, 1, 0.5f, 0.5f, 2};
    std::vector<int32_t> left{-1, -1, -1, 0, 3}, right{-1, -1, -1, 1, 2}, rep{0, 1, 2, 0, 0};
    std::vector<float> intensity{1, 2, 3, 3, 1, 1, 0.5f, 0.5f, 2, 4, 3, 4, 4.5f, 3.5f, 6};
    std::vector<float> box_min{-0.5f, 0.1f, 1, 0.6f, -0.2f, 1.5f, 0.2f, 0.9f, 0.8f, -0.5f, -0.2f, 1, -0.5f, -0.2f, 0.8f};
    std::vector<float> box_max{-0.5f, 0.1f, 1, 0.6f, -0.2f, 1.5f, 0.2f, 0.9f, 0.8f, 0.6f, 0.1f, 1.5f, 0.6f, 0.9f, 1.5f};
    std::vector<float> cone_axis = std::vector<float>(15, 0.f);
    std::vector<float> cone_cos = std::vector<float>(5, -1.f);

    GatherPoints points() const {
        return {position.data(), up.data(), up.data(), up.data(), material.data(), material.size()};
    }
    Materials materials() const { return {diffuse.data(), specular.data(), exponent.data(), 1}; }
    VPLs vpls() const { return {kind.data(), vpl_position.data(), vpl_normal.data(), vpl_intensity.data(), 3}; }
    std::vector<Tree> trees() const {
        return {Tree{kOmni, left.data(), right.data(), rep.data(), intensity.data(), box_min.data(),
                     box_max.data(), cone_axis.data(), cone_cos.data(), 5}};
    }
    // a = 0, no floor: every cut is refined to the leaves.
    CutParams params() const { return {0.f, 0.f, 100, {1e-2f, 0.f}, 1e-4f, {0.2126f, 0.7152f, 0.0722f}}; }
    LightcutsTile lightcuts() const { return {points(), materials(), vpls(), trees(), params()}; }
    CoherentTile coherent(int32_t block = 2) const {
        return {points(), px.data(), py.data(), materials(), vpls(), trees(), params(), block, 2};
    }
};

// Runs a tile to its end with nothing occluded and returns its radiance (n, 3).
template <typename Tile>
std::vector<double> run(Tile& tile, const LightcutsTile& (*cuts)(const Tile&)) {
    std::size_t rays = tile.begin().size();
    for (int wave = 0; tile.active(); ++wave) {
        expect(wave < 1000, "the tile did not finish");
        const std::vector<uint8_t> clear(rays, 0);
        rays = tile.advance(clear.data(), clear.size()).size();
    }
    std::vector<double> radiance(3 * 4);
    cuts(tile).radiance(radiance.data());
    return radiance;
}

const LightcutsTile& own(const LightcutsTile& t) { return t; }
const LightcutsTile& own_cuts(const CoherentTile& t) { return t.cuts(); }

// advance() with `wrong` answers for the rays of begin() must throw and change nothing:
// the tile then runs to the same radiance as an untouched one.
template <typename Tile>
void rejects_wrong_counts(Tile& tile, Tile& fresh, const LightcutsTile& (*cuts)(const Tile&)) {
    const std::size_t issued = tile.begin().size();
    expect(issued > 0, "begin() issued no rays");
    const std::vector<uint8_t> answers(issued + 1, 0);
    for (const std::size_t wrong : {std::size_t(0), issued - 1, issued + 1})
        expect_invalid([&] { tile.advance(answers.data(), wrong); },
                       std::to_string(wrong) + " answers for " + std::to_string(issued) + " rays");
    // The check comes before any change: the tile goes on from its first wave.
    std::size_t rays = issued;
    for (int wave = 0; tile.active(); ++wave) {
        expect(wave < 1000, "the tile did not finish");
        const std::vector<uint8_t> clear(rays, 0);
        rays = tile.advance(clear.data(), clear.size()).size();
    }
    std::vector<double> got(12), expected = run(fresh, cuts);
    cuts(tile).radiance(got.data());
    expect(got == expected, "the rejected answers changed the result");
}

}  // namespace

int main() {
    const Scene s;
    check("lightcuts_rejects_answers_not_matching_its_rays", [&] {
        LightcutsTile tile = s.lightcuts(), fresh = s.lightcuts();
        rejects_wrong_counts(tile, fresh, own);
    });
    check("coherent_rejects_answers_not_matching_its_rays", [&] {
        // 0 answers: count - block_rays_ used to wrap around (size_t) for the per-point cuts.
        CoherentTile tile = s.coherent(), fresh = s.coherent();
        rejects_wrong_counts(tile, fresh, own_cuts);
    });
    check("coherent_rejects_a_representative_neither_child_shares", [&] {
        Scene bad = s;
        bad.rep = {0, 1, 2, 0, 1};  // VPL 1 is below the root, but not its children's (0, 2)
        CoherentTile tile = bad.coherent();
        expect_invalid([&] { run(tile, own_cuts); }, "a root whose representative is neither child's");
    });
    check("coherent_blocks_at_the_largest_pixel_coordinates", [&] {
        // A block of side 2^31 - 1 with its points at its four corners: the coherence test's
        // squared pixel distances reach 2 (2^31 - 2)^2 < 2^63 (UBSan checks the int64 sums).
        Scene far = s;
        const int32_t big = 2147483646;
        far.px = {0, big, 0, big};
        far.py = {0, 0, big, big};
        CoherentTile tile = far.coherent(2147483647), reference = s.coherent();
        const std::vector<double> got = run(tile, own_cuts), expected = run(reference, own_cuts);
        expect(got == expected, "the image changed with the pixel coordinates");
    });
    check("heap_gives_the_largest_first_through_pushes_and_pops", [&] {
        // Random pushes and pops (a block's cut) against a sorted reference, many keys equal.
        std::vector<int> heap, reference;
        uint32_t state = 12345;
        const auto next = [&] { return state = state * 1664525u + 1013904223u; };
        for (int step = 0; step < 200000; ++step) {
            const int value = static_cast<int>(next() >> 24) % 50;
            const uint32_t op = (next() >> 16) % 3;
            if (op == 0 || heap.empty()) {
                heap_push(heap, value);
                reference.push_back(value);
            } else {
                const int top = heap.front(), largest = *std::max_element(reference.begin(), reference.end());
                if (top != largest) return expect(false, "the top is not the largest element");
                reference.erase(std::find(reference.begin(), reference.end(), largest));
                if (op == 1) {
                    if (heap_pop(heap) != largest) return expect(false, "heap_pop gave another element");
                } else {  // the top out and another in
                    heap_pop(heap);
                    heap_push(heap, value);
                    reference.push_back(value);
                }
            }
            if (heap.size() != reference.size()) return expect(false, "the heap lost or gained an element");
        }
        std::sort(reference.begin(), reference.end());
        while (!heap.empty()) {
            const int largest = reference.back();
            reference.pop_back();
            if (heap_pop(heap) != largest) return expect(false, "the heap's last pops are out of order");
        }
    });
    check("dary_heaps_give_the_largest_first_through_pushes_pops_replacements_and_builds", [&] {
        // The same against a sorted reference for heaps of 2, 3 and 4 children a slot (ranks
        // made unique, as a cut's are, from value and step), and heaps built from any order.
        const auto run = [&](auto arity) -> bool {
            constexpr std::size_t D = decltype(arity)::value;
            const auto rank = [](uint64_t v) { return v; };
            std::vector<uint64_t> heap, reference;
            uint32_t state = 777;
            const auto next = [&] { return state = state * 1664525u + 1013904223u; };
            for (uint64_t step = 0; step < 100000; ++step) {
                const uint64_t value = (uint64_t(next() >> 24) % 50) << 32 | step;
                const uint32_t op = (next() >> 16) % 4;
                if (op == 0 || heap.empty()) {
                    dary_push<D>(heap, value, rank(value), rank);
                    reference.push_back(value);
                } else if (op == 3 && step % 97 == 0) {  // rebuilt from its elements, reversed
                    std::reverse(heap.begin(), heap.end());
                    dary_make<D>(heap, rank);
                } else {
                    const uint64_t largest = *std::max_element(reference.begin(), reference.end());
                    if (heap.front() != largest) return expect(false, "the top is not the largest element"), false;
                    reference.erase(std::find(reference.begin(), reference.end(), largest));
                    if (op == 1) {
                        dary_pop<D>(heap, rank);
                    } else {
                        dary_replace_top<D>(heap, value, rank(value), rank);
                        reference.push_back(value);
                    }
                }
                if (heap.size() != reference.size()) return expect(false, "the heap lost or gained an element"), false;
            }
            std::sort(reference.begin(), reference.end());
            while (!heap.empty()) {
                if (heap.front() != reference.back()) return expect(false, "the last pops are out of order"), false;
                reference.pop_back();
                dary_pop<D>(heap, rank);
            }
            return true;
        };
        run(std::integral_constant<std::size_t, 2>{}) && run(std::integral_constant<std::size_t, 3>{}) &&
            run(std::integral_constant<std::size_t, 4>{});
    });
    check("heap_rank_orders_cut_entries_as_their_comparison_does", [&] {
        // The heaps compare one integer (heap_rank); every key error_key gives, zeros of
        // either sign, subnormals and infinities among its inputs, must order as operator<.
        const float values[] = {0.f, -0.f, 1e-45f, 1e-38f, 0.5f, 1.f, 2.f, 3e38f, INFINITY};
        std::vector<CutEntry> entries;
        for (float est : values) {
            if (est < 0.f || std::signbit(est)) continue;  // estimates are >= +0
            for (float upper : values)
                for (int32_t node : {0, 1, 7, 2147483647}) entries.push_back({error_key(est, upper), node, {}, {}});
        }
        entries.push_back({error_key(0.f, -0.f), 3, {}, {}});  // an upper bound of -0 (0 * -x)
        for (const CutEntry& a : entries)  // the rank from the fields (an entry just built) is the same
            if (heap_rank(a.key, a.node) != heap_rank(a))
                return expect(false, "heap_rank(key, node) differs from heap_rank(entry) at key " +
                                         std::to_string(a.key) + ", node " + std::to_string(a.node));
        for (const CutEntry& a : entries)
            for (const CutEntry& b : entries)
                if (std::isnan(a.key) || std::isnan(b.key)) continue;  // (inf - inf: no order either way)
                else if ((heap_rank(a) < heap_rank(b)) != (a < b))
                    return expect(false, "heap_rank orders keys " + std::to_string(a.key) + ", " +
                                             std::to_string(b.key) + " otherwise than operator<");
    });
    return failures ? 1 : 0;
}
