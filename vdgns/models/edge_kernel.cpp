// One message-passing block's edge work in one pass over the edges, for inference on the CPU.
//
// For the factored processor of vdgns.models.factored (a tanh edge MLP with one hidden layer,
// its last linear layer folded into the next consumer), a block's edges need
//
//     h_e = tanh(x_e @ P + S[sender(e)] + R[receiver(e)]),     summed_i = sum_{e -> i} h_e,
//
// where x_e is the previous block's hidden edge latent (or, for the first block, the edge
// encoder's hidden layer tanh(W0 a_e + b0) of the raw edge attributes a_e) and S, R are the
// per-node sender and receiver projections. Eager torch makes a pass over the edges for every
// one of those ops; here each tile of edges is gathered, multiplied, squashed, stored and summed
// while it sits in registers. Edges must be sorted by receiver: threads take disjoint ranges of
// receivers, so the sums need no atomics.
//
// Vectors use the compiler's generic vector types (GCC and Clang lower them to the machine's
// SIMD width: AVX-512, AVX2, NEON); widths are multiples of 16 floats.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <functional>

namespace {

typedef float v16 __attribute__((vector_size(64)));

inline v16 load(const float* p) {
  v16 v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void save(float* p, v16 v) { std::memcpy(p, &v, sizeof v); }
inline v16 splat(float a) { return v16{} + a; }

// tanh to float precision: x * p(x^2) / q(x^2), a rational minimax fit on [-7.9, 7.9] (the
// coefficients of Eigen's fast float tanh), clamped outside, where tanh is 1 in float.
inline v16 tanh16(v16 x) {
  const v16 hi = splat(7.90531110763549805f), lo = -hi;
  x = x < hi ? x : hi;
  x = x > lo ? x : lo;
  const v16 x2 = x * x;
  v16 p = splat(-2.76076847742355e-16f);
  p = p * x2 + 2.00018790482477e-13f;
  p = p * x2 + -8.60467152213735e-11f;
  p = p * x2 + 5.12229709037114e-08f;
  p = p * x2 + 1.48572235717979e-05f;
  p = p * x2 + 6.37261928875436e-04f;
  p = p * x2 + 4.89352455891786e-03f;
  v16 q = splat(1.19825839466702e-06f);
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

constexpr int kTile = 4;   // edges per tile: kTile x NV accumulators stay in registers
constexpr int kMaxK = 256; // widest edge input

template <int NV>
void edge_range(const Block& b, int64_t e0, int64_t e1) {
  constexpr int H = 16 * NV;
  const int64_t K = b.k;
  alignas(64) float x[kTile][kMaxK];
  for (int64_t e = e0; e < e1; e += kTile) {
    const int n = static_cast<int>(std::min<int64_t>(kTile, e1 - e));
    v16 acc[kTile][NV];
    for (int t = 0; t < kTile; ++t) {
      if (t >= n) {  // a short last tile: zero rows, computed and dropped
        std::memset(x[t], 0, sizeof(float) * K);
        for (int v = 0; v < NV; ++v) acc[t][v] = v16{};
        continue;
      }
      const float* s = b.sender + b.senders[e + t] * H;
      const float* r = b.receiver + b.receivers[e + t] * H;
      for (int v = 0; v < NV; ++v) acc[t][v] = load(s + 16 * v) + load(r + 16 * v);
      if (b.pre_weight != nullptr) {  // x = tanh(W0 a + b0), K a multiple of 16
        const float* a = b.src + (e + t) * b.kin;
        for (int64_t c = 0; c < K; c += 16) {
          v16 h = load(b.pre_bias + c);
          for (int64_t m = 0; m < b.kin; ++m) h += splat(a[m]) * load(b.pre_weight + m * K + c);
          save(x[t] + c, tanh16(h));
        }
      } else {
        std::memcpy(x[t], b.src + (e + t) * K, sizeof(float) * K);
      }
    }
    for (int64_t k = 0; k < K; ++k) {
      v16 p[NV];
      for (int v = 0; v < NV; ++v) p[v] = load(b.product + k * H + 16 * v);
      for (int t = 0; t < kTile; ++t) {
        const v16 a = splat(x[t][k]);
        for (int v = 0; v < NV; ++v) acc[t][v] += a * p[v];
      }
    }
    for (int t = 0; t < n; ++t) {
      float* out = b.summed + b.receivers[e + t] * H;
      float* kept = b.store == nullptr ? nullptr : b.store + (e + t) * H;
      for (int v = 0; v < NV; ++v) {
        const v16 h = tanh16(acc[t][v]);
        if (kept != nullptr) save(kept + 16 * v, h);
        save(out + 16 * v, load(out + 16 * v) + h);
      }
    }
  }
}

template <int NV>
void run_block(const Block& b, const int64_t* crow, int64_t n_nodes) {
  at::parallel_for(0, n_nodes, 64, [&](int64_t n0, int64_t n1) {
    edge_range<NV>(b, crow[n0], crow[n1]);
  });
}

void check(const at::Tensor& t, const char* name, int64_t dim, at::ScalarType type) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == type && t.dim() == dim &&
                  t.is_contiguous(),
              "vdgns edge kernel: ", name, " must be a contiguous CPU tensor of ", dim,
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

}  // namespace

TORCH_LIBRARY(vdgns_edges, m) {
  m.def("block(Tensor sender, Tensor receiver, Tensor src, Tensor product, Tensor? pre_weight, "
        "Tensor? pre_bias, Tensor senders, Tensor receivers, Tensor crow, Tensor(a!)? store) -> "
        "Tensor");
  m.impl("block", c10::DispatchKey::CPU, &edge_block);
}
