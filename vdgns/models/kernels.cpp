// Compiled CPU kernels of vdgns (vdgns/models/kernels.py builds and loads them), where eager
// torch makes a pass over memory per op and one fused pass does the same work.
//
// edge_block: one message-passing block's edge work, for inference.
// For the factored processor of vdgns.models.factored (a tanh edge MLP with one hidden layer,
// its last linear layer folded into the next consumer), a block's edges need
//
//     h_e = tanh(x_e @ P + S[sender(e)] + R[receiver(e)]),     summed_i = sum_{e -> i} h_e,
//
// where x_e is the previous block's hidden edge latent (or, for the first block, the edge
// encoder's hidden layer tanh(W0 a_e + b0) of the raw edge attributes a_e) and S, R are the
// per-node sender and receiver projections. Each tile of edges is gathered, multiplied,
// squashed, stored and summed while it sits in registers. Edges must be sorted by receiver:
// threads take disjoint ranges of receivers, so the sums need no atomics.
//
// motion_maps: the video encoder's pooled motion maps (vdgns.models.video.motion_maps) of
// uint8 videos, reading each frame's bytes once.
//
// radius_graph: fixed-radius neighbours by a cell list (vdgns.data.neighbors).
//
// edge_features: the normalised edge attributes [|d|, d] of every edge, d = x_receiver -
// x_sender (vdgns.data.features.edge_attributes), in one pass over the edges.
//
// w1_curves: the exact Wasserstein-1 distance between two equal-size particle sets at every
// frame of a rollout (vdgns.evaluation.metrics.wasserstein_curve). Between uniform sets of the
// same size the optimal transport plan is a permutation, so W1 is the mean cost of a min-cost
// assignment. Each frame is solved by shortest augmenting paths on reduced costs (the Hungarian
// method, Kuhn 1955 / Jonker and Volgenant 1987) started from the previous frame's column
// potentials: particles move little between frames, so most rows are matched on a zero reduced
// cost at once and only a few need an augmenting path. The value is the optimum, as from any
// exact solver (the plan may differ where several plans have the same cost).
//
// Vectors use the compiler's generic vector types at the machine's SIMD width: 16 floats with
// AVX-512, 8 otherwise (AVX2, NEON pairs). Wider generic vectors than the hardware's are lowered
// piece by piece and spill the tile's accumulators (docs/benchmarks.md, "an AVX2 CPU").
// Edge widths are multiples of 16 floats.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <functional>
#include <vector>

namespace {

#if defined(__AVX512F__)
constexpr int kW = 16;  // floats per vector
constexpr int kTile = 4;  // edges per tile: kTile x (H / kW) accumulators stay in registers
#else
constexpr int kW = 8;
constexpr int kTile = 1;  // 6 accumulators and 6 product rows of width 48 fill 12 of 16 ymm
#endif
typedef float vf __attribute__((vector_size(4 * kW)));

inline vf load(const float* p) {
  vf v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void save(float* p, vf v) { std::memcpy(p, &v, sizeof v); }
inline vf splat(float a) { return vf{} + a; }

// tanh to float precision: x * p(x^2) / q(x^2), a rational minimax fit on [-7.9, 7.9] (the
// coefficients of Eigen's fast float tanh), clamped outside, where tanh is 1 in float.
inline vf tanhv(vf x) {
  const vf hi = splat(7.90531110763549805f), lo = -hi;
  x = x < hi ? x : hi;
  x = x > lo ? x : lo;
  const vf x2 = x * x;
  vf p = splat(-2.76076847742355e-16f);
  p = p * x2 + 2.00018790482477e-13f;
  p = p * x2 + -8.60467152213735e-11f;
  p = p * x2 + 5.12229709037114e-08f;
  p = p * x2 + 1.48572235717979e-05f;
  p = p * x2 + 6.37261928875436e-04f;
  p = p * x2 + 4.89352455891786e-03f;
  vf q = splat(1.19825839466702e-06f);
  q = q * x2 + 1.18534705686654e-04f;
  q = q * x2 + 2.26843463243900e-03f;
  q = q * x2 + 4.89352518554385e-03f;
  return x * p / q;
}

struct Block {
  const float* sender;      // (N, H)
  const float* receiver;    // (N, H)
  const float* src;         // (E, K), or (E, Kin) with a pre-layer
  const float* product;     // (K, H)
  const float* pre_weight;  // (Kin, K), transposed; nullptr: no pre-layer
  const float* pre_bias;    // (K,)
  const int64_t* senders;   // (E,)
  const int64_t* receivers; // (E,), sorted
  float* store;             // (E, H) or nullptr; may be src itself (rows are read first)
  float* summed;            // (N, H), zeroed
  int64_t k, kin;
};

constexpr int kMaxK = 256; // widest edge input

template <int H16>
void edge_range(const Block& b, int64_t e0, int64_t e1) {
  constexpr int H = 16 * H16, NV = H / kW;
  const int64_t K = b.k;
  alignas(64) float x[kTile][kMaxK];
  for (int64_t e = e0; e < e1; e += kTile) {
    const int n = static_cast<int>(std::min<int64_t>(kTile, e1 - e));
    vf acc[kTile][NV];
    for (int t = 0; t < kTile; ++t) {
      if (t >= n) {  // a short last tile: zero rows, computed and dropped
        std::memset(x[t], 0, sizeof(float) * K);
        for (int v = 0; v < NV; ++v) acc[t][v] = vf{};
        continue;
      }
      const float* s = b.sender + b.senders[e + t] * H;
      const float* r = b.receiver + b.receivers[e + t] * H;
      for (int v = 0; v < NV; ++v) acc[t][v] = load(s + kW * v) + load(r + kW * v);
      if (b.pre_weight != nullptr) {  // x = tanh(W0 a + b0), K a multiple of 16
        const float* a = b.src + (e + t) * b.kin;
        for (int64_t c = 0; c < K; c += kW) {
          vf h = load(b.pre_bias + c);
          for (int64_t m = 0; m < b.kin; ++m) h += splat(a[m]) * load(b.pre_weight + m * K + c);
          save(x[t] + c, tanhv(h));
        }
      } else {
        std::memcpy(x[t], b.src + (e + t) * K, sizeof(float) * K);
      }
    }
    for (int64_t k = 0; k < K; ++k) {
      vf p[NV];
      for (int v = 0; v < NV; ++v) p[v] = load(b.product + k * H + kW * v);
      for (int t = 0; t < kTile; ++t) {
        const vf a = splat(x[t][k]);
        for (int v = 0; v < NV; ++v) acc[t][v] += a * p[v];
      }
    }
    for (int t = 0; t < n; ++t) {
      float* out = b.summed + b.receivers[e + t] * H;
      float* kept = b.store == nullptr ? nullptr : b.store + (e + t) * H;
      for (int v = 0; v < NV; ++v) {
        const vf h = tanhv(acc[t][v]);
        if (kept != nullptr) save(kept + kW * v, h);
        save(out + kW * v, load(out + kW * v) + h);
      }
    }
  }
}

template <int H16>
void run_block(const Block& b, const int64_t* crow, int64_t n_nodes) {
  at::parallel_for(0, n_nodes, 64, [&](int64_t n0, int64_t n1) {
    edge_range<H16>(b, crow[n0], crow[n1]);
  });
}

void check(const at::Tensor& t, const char* name, int64_t dim, at::ScalarType type) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == type && t.dim() == dim &&
                  t.is_contiguous(),
              "vdgns kernel: ", name, " must be a contiguous CPU tensor of ", dim,
              " dimension(s) and type ", type, ", got ", t.scalar_type(), " ", t.sizes());
}

// summed (N, H) of one block; `store` (E, H) receives the hidden edge latents when defined.
at::Tensor edge_block(const at::Tensor& sender, const at::Tensor& receiver, const at::Tensor& src,
                      const at::Tensor& product, const std::optional<at::Tensor>& pre_weight,
                      const std::optional<at::Tensor>& pre_bias, const at::Tensor& senders,
                      const at::Tensor& receivers, const at::Tensor& crow,
                      const std::optional<at::Tensor>& store) {
  check(sender, "sender", 2, at::kFloat);
  check(receiver, "receiver", 2, at::kFloat);
  check(src, "src", 2, at::kFloat);
  check(product, "product", 2, at::kFloat);
  check(senders, "senders", 1, at::kLong);
  check(receivers, "receivers", 1, at::kLong);
  check(crow, "crow", 1, at::kLong);
  const int64_t n = sender.size(0), h = sender.size(1), e = src.size(0), k = product.size(0);
  TORCH_CHECK(h % 16 == 0 && h <= 128, "vdgns edge kernel: width ", h, " is not 16..128 in 16s");
  TORCH_CHECK(receiver.sizes() == sender.sizes() && product.size(1) == h && k <= kMaxK &&
                  senders.size(0) == e && receivers.size(0) == e && crow.size(0) == n + 1,
              "vdgns edge kernel: inconsistent shapes");
  Block b{sender.data_ptr<float>(), receiver.data_ptr<float>(), src.data_ptr<float>(),
          product.data_ptr<float>(), nullptr, nullptr, senders.data_ptr<int64_t>(),
          receivers.data_ptr<int64_t>(), nullptr, nullptr, k, src.size(1)};
  if (pre_weight.has_value()) {
    check(*pre_weight, "pre_weight", 2, at::kFloat);
    check(*pre_bias, "pre_bias", 1, at::kFloat);
    TORCH_CHECK(k % 16 == 0 && pre_weight->size(0) == src.size(1) && pre_weight->size(1) == k &&
                    pre_bias->size(0) == k,
                "vdgns edge kernel: inconsistent pre-layer shapes");
    b.pre_weight = pre_weight->data_ptr<float>();
    b.pre_bias = pre_bias->data_ptr<float>();
  } else {
    TORCH_CHECK(src.size(1) == k, "vdgns edge kernel: src has ", src.size(1), " columns, not ", k);
  }
  if (store.has_value()) {
    check(*store, "store", 2, at::kFloat);
    TORCH_CHECK(store->size(0) >= e && store->size(1) == h, "vdgns edge kernel: store shape");
    b.store = store->data_ptr<float>();
  }
  const int64_t* c = crow.data_ptr<int64_t>();
  const int64_t* rec = receivers.data_ptr<int64_t>();
  TORCH_CHECK(c[0] == 0 && c[n] == e && (e == 0 || (rec[0] >= 0 && rec[e - 1] < n)),
              "vdgns edge kernel: crow does not match the (sorted) receivers");
  const int64_t* snd = senders.data_ptr<int64_t>();
  const int64_t bad = at::parallel_reduce(
      0, e, 1 << 16, int64_t(0),
      [&](int64_t e0, int64_t e1, int64_t acc) {
        for (int64_t i = e0; i < e1; ++i) acc += (snd[i] < 0) | (snd[i] >= n);
        return acc;
      },
      std::plus<int64_t>());
  TORCH_CHECK(bad == 0, "vdgns edge kernel: ", bad, " sender indices outside 0..", n - 1);
  at::Tensor summed = at::zeros({n, h}, sender.options());
  b.summed = summed.data_ptr<float>();
  switch (h / 16) {
    case 1: run_block<1>(b, c, n); break;
    case 2: run_block<2>(b, c, n); break;
    case 3: run_block<3>(b, c, n); break;
    case 4: run_block<4>(b, c, n); break;
    case 5: run_block<5>(b, c, n); break;
    case 6: run_block<6>(b, c, n); break;
    case 7: run_block<7>(b, c, n); break;
    default: run_block<8>(b, c, n); break;
  }
  return summed;
}

// Motion maps of a uint8 (B, F, H, W, C) video: out[b, f, i, j] is the share of the pixels of
// block (i, j) (pool x pool) where some channel changed by more than `threshold` (0..254) since
// frame f - 1; 0 at f = 0. Threads take whole frames. Per pixel row, on the flat bytes (loops the
// compiler vectorises): d = |now - before| per byte, then per byte position whether the largest
// of the C bytes from it on exceeds the threshold (at a pixel's first byte: whether the pixel
// moved), summed over the block's rows; the block sums then read every pixel's first byte.
template <int C>
void motion_frame(const uint8_t* __restrict__ now, const uint8_t* __restrict__ before,
                  float* __restrict__ out, int64_t height, int64_t width, int64_t channels,
                  int64_t pool, uint8_t threshold, uint8_t* __restrict__ d,
                  uint8_t* __restrict__ acc) {
  const int64_t c = C > 0 ? C : channels, w = width / pool, row = width * c;
  const float area = static_cast<float>(pool * pool);
  for (int64_t k = row; k < row + c; ++k) d[k] = 0;  // padding read by the last pixel
  for (int64_t by = 0; by < height / pool; ++by) {
    std::fill(acc, acc + row, uint8_t(0));
    for (int64_t y = by * pool; y < (by + 1) * pool; ++y) {
      const uint8_t* p = now + y * row;
      const uint8_t* q = before + y * row;
      for (int64_t j = 0; j < row; ++j) {
        const uint8_t a = p[j], b = q[j];
        d[j] = static_cast<uint8_t>(std::max(a, b) - std::min(a, b));
      }
      if constexpr (C == 3) {  // written out, so the compiler vectorises it
        for (int64_t j = 0; j < row; ++j) {
          const uint8_t largest = std::max(d[j], std::max(d[j + 1], d[j + 2]));
          acc[j] = static_cast<uint8_t>(acc[j] + (largest > threshold));
        }
      } else {
        for (int64_t j = 0; j < row; ++j) {
          uint8_t largest = d[j];
          for (int64_t k = 1; k < c; ++k) largest = std::max(largest, d[j + k]);
          acc[j] = static_cast<uint8_t>(acc[j] + (largest > threshold));
        }
      }
    }
    float* dest = out + by * w;
    for (int64_t bx = 0; bx < w; ++bx) {
      int32_t sum = 0;
      for (int64_t x = bx * pool; x < (bx + 1) * pool; ++x) sum += acc[x * c];
      dest[bx] = static_cast<float>(sum) / area;
    }
  }
}

at::Tensor motion_maps(const at::Tensor& video, int64_t threshold, int64_t pool) {
  check(video, "video", 5, at::kByte);
  const int64_t batch = video.size(0), frames = video.size(1), height = video.size(2),
                width = video.size(3), channels = video.size(4);
  TORCH_CHECK(pool >= 1 && height % pool == 0 && width % pool == 0,
              "vdgns motion maps: pool ", pool, " does not divide the ", height, " x ", width,
              " frames");
  const int64_t h = height / pool, w = width / pool, frame = height * width * channels;
  at::Tensor out = at::zeros({batch, frames, h, w}, video.options().dtype(at::kFloat));
  if (frames < 2) return out;
  const uint8_t* v = video.data_ptr<uint8_t>();
  float* o = out.data_ptr<float>();
  TORCH_CHECK(threshold >= 0 && threshold < 255 && pool < 256,
              "vdgns motion maps: threshold ", threshold, " not in 0..254 or pool ", pool,
              " over 255");
  const uint8_t t = static_cast<uint8_t>(threshold);
  at::parallel_for(0, batch * (frames - 1), 8, [&](int64_t i0, int64_t i1) {
    std::vector<uint8_t> moved(width * channels + channels), counts(width * channels);
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t b = i / (frames - 1), f = i % (frames - 1) + 1;
      const uint8_t* now = v + (b * frames + f) * frame;
      float* dest = o + (b * frames + f) * h * w;
      if (channels == 3) {
        motion_frame<3>(now, now - frame, dest, height, width, channels, pool, t, moved.data(),
                        counts.data());
      } else {
        motion_frame<0>(now, now - frame, dest, height, width, channels, pool, t, moved.data(),
                        counts.data());
      }
    }
  });
  return out;
}

// Fixed-radius neighbours (vdgns.data.neighbors.radius_graph, method "compiled"): a cell list
// of side r (1 + slack), each receiver's candidates from its 3^D neighbouring cells, the same
// exact test as the torch back ends (the squared differences summed coordinate by coordinate in
// T, rounded at every step: no fused multiply-add here, then sqrt, then < r cast to T), and each
// receiver's senders sorted. Threads take ranges of receivers.
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")

template <typename T, int D>
inline bool within(const T* a, const T* b, T r) {
  T sq = 0;
  for (int d = 0; d < D; ++d) {
    const T diff = a[d] - b[d];
    const T term = diff * diff;
    sq = d == 0 ? term : sq + term;
  }
  return std::sqrt(sq) < r;
}

template <typename T, int D>
at::Tensor neighbours(const at::Tensor& pos, double r, const std::optional<at::Tensor>& batch,
                      bool loop) {
  const int64_t n = pos.size(0);
  const T* x = pos.data_ptr<T>();
  const int64_t* graph = batch.has_value() ? batch->data_ptr<int64_t>() : nullptr;
  const double side = r * (1.0 + 1e-5);
  double origin[D];
  for (int d = 0; d < D; ++d) origin[d] = static_cast<double>(x[d]);
  for (int64_t i = 1; i < n; ++i)
    for (int d = 0; d < D; ++d) origin[d] = std::min(origin[d], static_cast<double>(x[i * D + d]));
  using Key = std::array<int64_t, D + 1>;  // (graph, cell_0, ..., cell_{D-1})
  std::vector<Key> key(n);
  for (int64_t i = 0; i < n; ++i) {
    key[i][0] = graph == nullptr ? 0 : graph[i];
    for (int d = 0; d < D; ++d)
      key[i][d + 1] = static_cast<int64_t>(
          std::floor((static_cast<double>(x[i * D + d]) - origin[d]) / side));
  }
  std::vector<int64_t> order(n);
  for (int64_t i = 0; i < n; ++i) order[i] = i;
  std::sort(order.begin(), order.end(), [&](int64_t a, int64_t b) {
    return key[a] != key[b] ? key[a] < key[b] : a < b;
  });
  std::vector<Key> cells;  // the occupied cells, sorted; cell c holds order[start[c] .. start[c + 1])
  std::vector<int64_t> start, cell_of(n);
  for (int64_t k = 0; k < n; ++k) {
    const int64_t i = order[k];
    if (cells.empty() || cells.back() != key[i]) {
      cells.push_back(key[i]);
      start.push_back(k);
    }
    cell_of[i] = static_cast<int64_t>(cells.size()) - 1;
  }
  start.push_back(n);
  const int64_t n_cells = static_cast<int64_t>(cells.size());
  int64_t n_offsets = 1;
  for (int d = 0; d < D; ++d) n_offsets *= 3;
  std::vector<int64_t> around(n_cells * n_offsets, -1);  // neighbouring occupied cells, or -1
  at::parallel_for(0, n_cells, 256, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      for (int64_t o = 0; o < n_offsets; ++o) {
        Key probe = cells[c];
        int64_t rest = o;
        for (int d = 0; d < D; ++d) {
          probe[d + 1] += rest % 3 - 1;
          rest /= 3;
        }
        auto it = std::lower_bound(cells.begin(), cells.end(), probe);
        if (it != cells.end() && *it == probe) around[c * n_offsets + o] = it - cells.begin();
      }
    }
  });
  std::vector<T> sorted_x(n * D);  // positions in cell order: each cell's candidates contiguous
  for (int64_t k = 0; k < n; ++k)
    for (int d = 0; d < D; ++d) sorted_x[k * D + d] = x[order[k] * D + d];
  const T rt = static_cast<T>(r);
  const int64_t n_chunks = std::max<int64_t>(1, std::min<int64_t>(n / 512, 256));
  std::vector<std::vector<int64_t>> found(n_chunks), counts(n_chunks);
  at::parallel_for(0, n_chunks, 1, [&](int64_t k0, int64_t k1) {
    std::vector<int64_t> hits;
    std::vector<uint64_t> bits;
    for (int64_t k = k0; k < k1; ++k) {
      const int64_t i0 = n * k / n_chunks, i1 = n * (k + 1) / n_chunks;
      std::vector<int64_t>& out = found[k];
      counts[k].resize(i1 - i0);
      for (int64_t i = i0; i < i1; ++i) {
        const int64_t* near = around.data() + cell_of[i] * n_offsets;
        int64_t candidates = 0;
        for (int64_t o = 0; o < n_offsets; ++o)
          if (near[o] >= 0) candidates += start[near[o] + 1] - start[near[o]];
        hits.resize(candidates);
        int64_t count = 0, lo = n, hi = -1;
        T xi[D];
        for (int d = 0; d < D; ++d) xi[d] = x[i * D + d];
        for (int64_t o = 0; o < n_offsets; ++o) {
          if (near[o] < 0) continue;
          for (int64_t m = start[near[o]]; m < start[near[o] + 1]; ++m) {
            const int64_t j = order[m];
            const bool keep = within<T, D>(xi, sorted_x.data() + m * D, rt) && (loop || j != i);
            hits[count] = j;  // written always, kept when counted (no branch)
            count += keep;
          }
        }
        for (int64_t c = 0; c < count; ++c) {
          lo = std::min(lo, hits[c]);
          hi = std::max(hi, hits[c]);
        }
        if (count > 0 && hi - lo < 4096) {  // a bitmap over lo..hi gives the senders in order
          const int64_t words = (hi - lo) / 64 + 1;
          bits.assign(words, 0);
          for (int64_t c = 0; c < count; ++c)
            bits[(hits[c] - lo) >> 6] |= uint64_t(1) << ((hits[c] - lo) & 63);
          for (int64_t w = 0; w < words; ++w)
            for (uint64_t word = bits[w]; word != 0; word &= word - 1)
              out.push_back(lo + w * 64 + __builtin_ctzll(word));
        } else {
          std::sort(hits.begin(), hits.begin() + count);
          out.insert(out.end(), hits.begin(), hits.begin() + count);
        }
        counts[k][i - i0] = count;
      }
    }
  });
  std::vector<int64_t> offset(n_chunks + 1, 0);
  for (int64_t k = 0; k < n_chunks; ++k) offset[k + 1] = offset[k] + found[k].size();
  at::Tensor edges = at::empty({2, offset[n_chunks]}, pos.options().dtype(at::kLong));
  int64_t* senders = edges.data_ptr<int64_t>();
  int64_t* receivers = senders + offset[n_chunks];
  at::parallel_for(0, n_chunks, 1, [&](int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; ++k) {
      std::copy(found[k].begin(), found[k].end(), senders + offset[k]);
      int64_t e = offset[k];
      const int64_t i0 = n * k / n_chunks;
      for (size_t i = 0; i < counts[k].size(); ++i)
        for (int64_t c = 0; c < counts[k][i]; ++c) receivers[e++] = i0 + static_cast<int64_t>(i);
    }
  });
  return edges;
}

// Normalised edge attributes ((|d|, d_0, .., d_{D-1}) - mean) / std, d = x[receiver] -
// x[sender], per edge in T: the operations of the torch path (vdgns.data.features), which equal
// these up to the rounding of |d| (no fused multiply-add here either). Threads take edge ranges.
template <typename T>
at::Tensor edge_features_impl(const at::Tensor& pos, const at::Tensor& edge_index,
                              const at::Tensor& mean, const at::Tensor& std) {
  const int64_t e = edge_index.size(1), d = pos.size(1), w = d + 1;
  at::Tensor out = at::empty({e, w}, pos.options());
  const T* x = pos.data_ptr<T>();
  const int64_t* snd = edge_index.data_ptr<int64_t>();
  const int64_t* rcv = snd + e;
  const T* mu = mean.data_ptr<T>();
  const T* sd = std.data_ptr<T>();
  T* o = out.data_ptr<T>();
  at::parallel_for(0, e, 4096, [&](int64_t e0, int64_t e1) {
    T diff[3];
    for (int64_t k = e0; k < e1; ++k) {
      const T* a = x + rcv[k] * d;
      const T* b = x + snd[k] * d;
      T sq = 0;
      for (int64_t c = 0; c < d; ++c) {
        diff[c] = a[c] - b[c];
        const T term = diff[c] * diff[c];
        sq = c == 0 ? term : sq + term;
      }
      T* row = o + k * w;
      row[0] = (std::sqrt(sq) - mu[0]) / sd[0];
      for (int64_t c = 0; c < d; ++c) row[c + 1] = (diff[c] - mu[c + 1]) / sd[c + 1];
    }
  });
  return out;
}

at::Tensor edge_features(const at::Tensor& pos, const at::Tensor& edge_index,
                         const at::Tensor& mean, const at::Tensor& std) {
  TORCH_CHECK(pos.device().is_cpu() && pos.dim() == 2 && pos.size(1) >= 1 && pos.size(1) <= 3 &&
                  pos.is_contiguous() &&
                  (pos.scalar_type() == at::kFloat || pos.scalar_type() == at::kDouble),
              "vdgns edge_features: pos must be a contiguous float32/float64 (N, D) CPU tensor "
              "with D <= 3, got ", pos.scalar_type(), " ", pos.sizes());
  TORCH_CHECK(edge_index.dim() == 2 && edge_index.size(0) == 2 && edge_index.is_contiguous() &&
                  edge_index.scalar_type() == at::kLong && edge_index.device().is_cpu(),
              "vdgns edge_features: edge_index must be a contiguous (2, E) long CPU tensor, got ",
              edge_index.scalar_type(), " ", edge_index.sizes());
  for (const at::Tensor* t : {&mean, &std})
    TORCH_CHECK(t->dim() == 1 && t->size(0) == pos.size(1) + 1 && t->is_contiguous() &&
                    t->scalar_type() == pos.scalar_type() && t->device().is_cpu(),
                "vdgns edge_features: mean and std must be contiguous (D + 1,) CPU tensors of "
                "pos's dtype, got ", t->scalar_type(), " ", t->sizes());
  if (pos.scalar_type() == at::kDouble) return edge_features_impl<double>(pos, edge_index, mean, std);
  return edge_features_impl<float>(pos, edge_index, mean, std);
}

#pragma GCC pop_options

at::Tensor radius_graph(const at::Tensor& pos, double r, const std::optional<at::Tensor>& batch,
                        bool loop) {
  TORCH_CHECK(pos.device().is_cpu() && pos.dim() == 2 && pos.is_contiguous() &&
                  pos.size(1) >= 1 && pos.size(1) <= 3 &&
                  (pos.scalar_type() == at::kFloat || pos.scalar_type() == at::kDouble),
              "vdgns radius graph: pos must be a contiguous (N, 1..3) float CPU tensor, got ",
              pos.scalar_type(), " ", pos.sizes());
  TORCH_CHECK(r > 0, "vdgns radius graph: r must be > 0");
  if (batch.has_value()) check(*batch, "batch", 1, at::kLong);
  if (pos.size(0) == 0) return at::empty({2, 0}, pos.options().dtype(at::kLong));
  const bool single = pos.scalar_type() == at::kFloat;
  switch (pos.size(1)) {
    case 1: return single ? neighbours<float, 1>(pos, r, batch, loop)
                          : neighbours<double, 1>(pos, r, batch, loop);
    case 2: return single ? neighbours<float, 2>(pos, r, batch, loop)
                          : neighbours<double, 2>(pos, r, batch, loop);
    default: return single ? neighbours<float, 3>(pos, r, batch, loop)
                           : neighbours<double, 3>(pos, r, batch, loop);
  }
}

// ---------------------------------------------------------------------------- W1 of rollouts

// Euclidean costs between the rows of x (n, D) and y (n, D), row-major into c (n, n).
void costs(const double* __restrict__ x, const double* __restrict__ y, int64_t n, int64_t d,
           double* __restrict__ c) {
  if (d == 2) {
    for (int64_t i = 0; i < n; ++i) {
      const double x0 = x[2 * i], x1 = x[2 * i + 1];
      double* row = c + i * n;
      for (int64_t j = 0; j < n; ++j) {
        const double a = x0 - y[2 * j], b = x1 - y[2 * j + 1];
        row[j] = std::sqrt(a * a + b * b);
      }
    }
    return;
  }
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < n; ++j) {
      double s = 0;
      for (int64_t k = 0; k < d; ++k) {
        const double a = x[i * d + k] - y[j * d + k];
        s += a * a;
      }
      c[i * n + j] = std::sqrt(s);
    }
}

// The assignments of one pair's frames, sharing the column potentials from frame to frame.
// Rows and columns count from 1; 0 means none. Reduced costs c_ij - u_i - v_j stay >= 0, and 0
// on the matched pairs.
struct Assignment {
  int64_t n;
  std::vector<double> c, u, v, dist;
  std::vector<int64_t> row_of, col_of, pred, rest, scanned;

  explicit Assignment(int64_t n)
      : n(n), c(n * n), u(n + 1), v(n + 1, 0.0), dist(n + 1), row_of(n + 1), col_of(n + 1),
        pred(n + 1), rest(n) {}

  const double* row(int64_t i) const { return c.data() + (i - 1) * n - 1; }  // row(i)[j], j >= 1

  // the optimal total cost of c; the potentials v are kept for the next call
  double solve() {
    std::fill(row_of.begin(), row_of.end(), 0);
    std::fill(col_of.begin(), col_of.end(), 0);
    // feasible row potentials for the kept v; every row whose cheapest column is still free is
    // matched on it (a zero reduced cost), the others wait for an augmenting path
    std::vector<int64_t> open;
    for (int64_t i = 1; i <= n; ++i) {
      const double* ci = row(i);
      double best = INFINITY;
      int64_t arg = 1;
      for (int64_t j = 1; j <= n; ++j) {
        const double r = ci[j] - v[j];
        if (r < best) best = r, arg = j;
      }
      u[i] = best;
      if (row_of[arg] == 0) row_of[arg] = i, col_of[i] = arg;
      else open.push_back(i);
    }
    for (int64_t i : open) augment(i);
    double total = 0;
    for (int64_t j = 1; j <= n; ++j) total += row(row_of[j])[j];
    return total;
  }

  // a shortest augmenting path from the free row i0: Dijkstra on the reduced costs over the
  // columns not yet scanned, the potentials updated once at the end (Jonker and Volgenant)
  void augment(int64_t i0) {
    int64_t left = n, at = 0;
    for (int64_t k = 0; k < n; ++k) rest[k] = k + 1;
    scanned.clear();
    double low = INFINITY;
    const double* c0 = row(i0);
    for (int64_t k = 0; k < n; ++k) {
      const int64_t j = k + 1;
      dist[j] = c0[j] - u[i0] - v[j], pred[j] = i0;
      if (dist[j] < low) low = dist[j], at = k;
    }
    int64_t sink;
    for (;;) {  // `low` is the distance of column rest[at], the nearest not scanned
      const int64_t j = rest[at];
      if (row_of[j] == 0) {
        sink = j;
        break;
      }
      rest[at] = rest[--left];
      scanned.push_back(j);
      const int64_t i = row_of[j];  // reached through its tight edge
      const double base = low - u[i];
      const double* ci = row(i);
      double next = INFINITY;
      for (int64_t k = 0; k < left; ++k) {
        const int64_t q = rest[k];
        const double d = base + ci[q] - v[q];
        if (d < dist[q]) dist[q] = d, pred[q] = i;
        if (dist[q] < next) next = dist[q], at = k;
      }
      low = next;
    }
    for (int64_t j : scanned) {
      const double t = low - dist[j];
      v[j] -= t;
      u[row_of[j]] += t;
    }
    u[i0] += low;
    for (int64_t j = sink;;) {  // flip the path
      const int64_t i = pred[j], was = col_of[i];
      row_of[j] = i, col_of[i] = j;
      if (i == i0) break;
      j = was;
    }
  }
};

at::Tensor w1_curve(const at::Tensor& truth, const at::Tensor& pred) {
  const int64_t frames = truth.size(0), n = truth.size(1), d = truth.size(2);
  at::Tensor out = at::empty({frames}, truth.options());
  const double* x = truth.data_ptr<double>();
  const double* y = pred.data_ptr<double>();
  double* w = out.data_ptr<double>();
  Assignment a(n);
  for (int64_t t = 0; t < frames; ++t) {
    const double* xt = x + t * n * d;
    const double* yt = y + t * n * d;
    bool finite = true;
    for (int64_t k = 0; k < n * d; ++k) finite &= std::isfinite(xt[k]) && std::isfinite(yt[k]);
    if (!finite) {
      w[t] = INFINITY;
      continue;
    }
    costs(xt, yt, n, d, a.c.data());
    w[t] = a.solve() / static_cast<double>(n);
  }
  return out;
}

std::vector<at::Tensor> w1_curves(at::TensorList truth, at::TensorList pred) {
  TORCH_CHECK(truth.size() == pred.size(), "vdgns W1: ", truth.size(), " true and ",
              pred.size(), " predicted rollouts");
  for (size_t r = 0; r < truth.size(); ++r) {
    const at::Tensor &t = truth[r], &p = pred[r];
    TORCH_CHECK(t.device().is_cpu() && p.device().is_cpu() && t.dim() == 3 &&
                    t.sizes() == p.sizes() && t.scalar_type() == at::kDouble &&
                    p.scalar_type() == at::kDouble && t.is_contiguous() && p.is_contiguous() &&
                    t.size(1) > 0 && t.size(2) > 0,
                "vdgns W1: rollout ", r, " needs two contiguous float64 (T, N, D) CPU tensors of "
                "the same shape with N, D > 0, got ", t.scalar_type(), " ", t.sizes(), " and ",
                p.scalar_type(), " ", p.sizes());
  }
  std::vector<at::Tensor> out(truth.size());
  at::parallel_for(0, static_cast<int64_t>(truth.size()), 1, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) out[r] = w1_curve(truth[r], pred[r]);
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(vdgns, m) {
  m.def("radius_graph(Tensor pos, float r, Tensor? batch, bool loop) -> Tensor");
  m.impl("radius_graph", c10::DispatchKey::CPU, &radius_graph);
  m.def("edge_block(Tensor sender, Tensor receiver, Tensor src, Tensor product, "
        "Tensor? pre_weight, Tensor? pre_bias, Tensor senders, Tensor receivers, Tensor crow, "
        "Tensor(a!)? store) -> Tensor");
  m.impl("edge_block", c10::DispatchKey::CPU, &edge_block);
  m.def("edge_features(Tensor pos, Tensor edge_index, Tensor mean, Tensor std) -> Tensor");
  m.impl("edge_features", c10::DispatchKey::CPU, &edge_features);
  m.def("motion_maps(Tensor video, int threshold, int pool) -> Tensor");
  m.impl("motion_maps", c10::DispatchKey::CPU, &motion_maps);
  m.def("w1_curves(Tensor[] truth, Tensor[] pred) -> Tensor[]");
  m.impl("w1_curves", c10::DispatchKey::CPU, &w1_curves);
}
