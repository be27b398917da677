// The official dvr.cu render_forward_cuda_kernel, compiled unchanged for the CPU.
#include <cstdio>
#include <cstdlib>
#include <cmath>
#include <cfloat>
#include <cassert>
#include <vector>
#include <algorithm>
using std::max; using std::min;
#define __global__
struct int3 { int x, y, z; };
static int3 make_int3(int x, int y, int z) { return {x, y, z}; }
struct Dim { unsigned x, y; } blockIdx, blockDim, threadIdx;
enum PhaseName {TEST, TRAIN};
namespace torch { struct RestrictPtrTraits {};
template <typename T, int N, typename P> struct PackedTensorAccessor32;
template <typename T, int N> struct Sub { T* p; const long* st; Sub<T, N - 1> operator[](long i) const { return {p + i * st[0], st + 1}; } };
template <typename T> struct Sub<T, 1> { T* p; const long* st; T& operator[](long i) const { return p[i * st[0]]; } };
template <typename T, int N, typename P> struct PackedTensorAccessor32 {
  T* p; long sz[N]; long st[N];
  PackedTensorAccessor32(T* d, std::vector<long> s) : p(d) { long a = 1; for (int i = N - 1; i >= 0; i--) { sz[i] = s[i]; st[i] = a; a *= s[i]; } }
  auto operator[](long i) const { if constexpr (N == 1) return p[i * st[0]]; else return Sub<T, N - 1>{p + i * st[0], st + 1}; }
  long size(int d) const { return sz[d]; }
}; }
#include "defs.inc"  // MAX_D, MAX_STEP: dvr.cu lines 12-13
#include "kernel.inc"  // render_forward_cuda_kernel, unchanged
// stdin: X Y Z, then X*Y*Z floats sigma in (Z,Y,X) order, then origin xyz (voxel units), M, M*3 points.
int main() {
  long X, Y, Z; if (scanf("%ld %ld %ld", &X, &Y, &Z) != 3) return 1;
  std::vector<float> sigma(X * Y * Z); for (auto& v : sigma) if (scanf("%f", &v) != 1) return 1;
  std::vector<float> origin(3); for (auto& v : origin) if (scanf("%f", &v) != 1) return 1;
  long M; if (scanf("%ld", &M) != 1) return 1;
  std::vector<float> pts(M * 3); for (auto& v : pts) if (scanf("%f", &v) != 1) return 1;
  std::vector<float> tindex(M, 0), pred(M, -1), gt(M, -1), coord(M * 3, 0);
  torch::PackedTensorAccessor32<float, 5, torch::RestrictPtrTraits> s(sigma.data(), {1, 1, Z, Y, X});
  torch::PackedTensorAccessor32<float, 3, torch::RestrictPtrTraits> o(origin.data(), {1, 1, 3}), p(pts.data(), {1, M, 3}), ci(coord.data(), {1, M, 3});
  torch::PackedTensorAccessor32<float, 2, torch::RestrictPtrTraits> ti(tindex.data(), {1, M}), pd(pred.data(), {1, M}), gd(gt.data(), {1, M});
  blockDim.x = 1; blockIdx.y = 0; threadIdx.x = 0;
  for (long c = 0; c < M; c++) { blockIdx.x = c; render_forward_cuda_kernel<float>(s, o, p, ti, pd, gd, ci, TEST); }
  for (long c = 0; c < M; c++) printf("%.9g %d %d %d\n", pred[c], (int)coord[3 * c], (int)coord[3 * c + 1], (int)coord[3 * c + 2]);
}
