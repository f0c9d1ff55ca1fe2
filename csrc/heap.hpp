// Max-heaps over a std::vector. Binary ones as std::push_heap / std::pop_heap lay them out
// (the same moves, so the same order of elements: a block's cut), and D-ary ones by an
// integer rank (a point's cut), both written so that the element being placed stays in
// registers: std::push_heap's pattern (store at the end, then load it back field by field)
// defeated store-to-load forwarding on the 32-byte cut entries and cost more than the sift.
#pragma once
#include <cstddef>
#include <vector>

namespace clc {

// Places `value` at `hole` or above it, moving smaller ancestors down.
template <typename T, typename Less>
void sift_up(std::vector<T>& h, std::size_t hole, const T& value, Less less) {
    while (hole > 0) {
        const std::size_t parent = (hole - 1) / 2;
        if (!less(h[parent], value)) break;
        h[hole] = h[parent];
        hole = parent;
    }
    h[hole] = value;
}

template <typename T, typename Less>
void heap_push(std::vector<T>& h, const T& value, Less less) {
    const std::size_t hole = h.size();
    h.emplace_back();
    sift_up(h, hole, value, less);
}

// Removes and returns the largest element (h must not be empty).
template <typename T, typename Less>
T heap_pop(std::vector<T>& h, Less less) {
    const T top = h.front();
    const T value = h.back();
    h.pop_back();
    const std::size_t len = h.size();
    if (len == 0) return top;
    // The hole goes down to a leaf along the larger children, then `value` climbs back up
    // (libstdc++'s __adjust_heap).
    std::size_t hole = 0, child = 0;
    while (child < (len - 1) / 2) {
        child = 2 * (child + 1);
        child -= static_cast<std::size_t>(less(h[child], h[child - 1]));  // (no branch to mispredict)
        h[hole] = h[child];
        hole = child;
    }
    if ((len & 1) == 0 && child == (len - 2) / 2) {
        child = 2 * (child + 1);
        h[hole] = h[child - 1];
        hole = child - 1;
    }
    sift_up(h, hole, value, less);
    return top;
}

// D-ary max-heaps by an integer rank that orders the elements totally (so the top does not
// depend on the layout): the children of slot k at D k + 1 .. D k + D. Fewer levels than a
// binary heap, and the largest of a slot's children found by compares of ranks, which
// compile to conditional moves, not branches (which child is largest is a coin toss).
//
// The element being placed comes with its rank `v`, which its caller may compute from the
// element's fields: an element just built was stored field by field, and a rank loaded in
// one piece across two of those stores waits for them to reach the cache (a failed
// store-to-load forwarding: 8% of a Lightcuts refinement's samples where it was so).
template <std::size_t D, typename T, typename Rank, typename K>
void dary_sift_down(std::vector<T>& h, std::size_t hole, const T& value, K v, Rank rank) {
    const std::size_t len = h.size();
    for (;;) {
        const std::size_t first = D * hole + 1;
        if (first >= len) break;
        const std::size_t end = first + D < len ? first + D : len;
        std::size_t best = first;
        auto top = rank(h[first]);
        for (std::size_t c = first + 1; c < end; ++c) {
            const auto r = rank(h[c]);
            best = top < r ? c : best;
            top = top < r ? r : top;
        }
        if (!(v < top)) break;
        h[hole] = h[best];
        hole = best;
    }
    h[hole] = value;
}

template <std::size_t D, typename T, typename Rank, typename K>
void dary_push(std::vector<T>& h, const T& value, K v, Rank rank) {
    std::size_t hole = h.size();
    h.emplace_back();
    while (hole > 0) {
        const std::size_t parent = (hole - 1) / D;
        if (!(rank(h[parent]) < v)) break;
        h[hole] = h[parent];
        hole = parent;
    }
    h[hole] = value;
}

// Replaces the largest element by `value` (h must not be empty).
template <std::size_t D, typename T, typename Rank, typename K>
void dary_replace_top(std::vector<T>& h, const T& value, K v, Rank rank) { dary_sift_down<D>(h, 0, value, v, rank); }

// Removes the largest element (h must not be empty).
template <std::size_t D, typename T, typename Rank>
void dary_pop(std::vector<T>& h, Rank rank) {
    const T last = h.back();
    h.pop_back();
    if (!h.empty()) dary_sift_down<D>(h, 0, last, rank(last), rank);
}

template <std::size_t D, typename T, typename Rank>
void dary_make(std::vector<T>& h, Rank rank) {
    if (h.size() < 2) return;
    for (std::size_t k = (h.size() - 2) / D + 1; k-- > 0;) {
        const T value = h[k];
        dary_sift_down<D>(h, k, value, rank(value), rank);
    }
}

template <typename T>
struct DefaultLess {
    bool operator()(const T& a, const T& b) const { return a < b; }
};

template <typename T>
void heap_push(std::vector<T>& h, const T& value) { heap_push(h, value, DefaultLess<T>{}); }

template <typename T>
T heap_pop(std::vector<T>& h) { return heap_pop(h, DefaultLess<T>{}); }

}  // namespace clc
