// Memory helpers shared by every kernel file: rounding to a multiple, 64-byte aligned
// allocation and the reusable aligned buffer.
#pragma once

#include <cstddef>
#include <cstdlib>
#include <memory>
#include <new>

#if defined(_MSC_VER)
#include <malloc.h>
#endif

namespace fgam {

// x rounded up to a multiple of m (x >= 0, m > 0).
constexpr std::ptrdiff_t round_up(std::ptrdiff_t x, std::ptrdiff_t m) {
  return (x + m - 1) / m * m;
}

// 64-byte aligned allocation (std::aligned_alloc does not exist on MSVC); bytes is rounded up
// to a multiple of 64 (at least 64). Throws std::bad_alloc.
inline void* aligned_alloc64(std::size_t bytes) {
  bytes = bytes == 0 ? 64
                     : static_cast<std::size_t>(round_up(static_cast<std::ptrdiff_t>(bytes), 64));
#if defined(_MSC_VER)
  void* p = _aligned_malloc(bytes, 64);
#else
  void* p = std::aligned_alloc(64, bytes);
#endif
  if (!p) throw std::bad_alloc();
  return p;
}

inline void aligned_free64(void* p) {
#if defined(_MSC_VER)
  _aligned_free(p);
#else
  std::free(p);
#endif
}

struct AlignedDeleter {
  void operator()(void* p) const { aligned_free64(p); }
};

// A 64-byte aligned buffer that grows on demand and is reused. Its contents are not
// initialised, and are kept only up to the next growth: every user writes what it reads.
template <class T>
class AlignedBuffer {
 public:
  T* get(std::size_t n) {
    if (n > cap_) {
      const std::size_t bytes = static_cast<std::size_t>(
          round_up(static_cast<std::ptrdiff_t>(n * sizeof(T)), 64));  // n > cap_ >= 0
      ptr_.reset(static_cast<T*>(aligned_alloc64(bytes)));
      cap_ = bytes / sizeof(T);
    }
    return ptr_.get();
  }
  const T* data() const { return ptr_.get(); }

 private:
  std::unique_ptr<T, AlignedDeleter> ptr_;
  std::size_t cap_ = 0;
};

}  // namespace fgam
