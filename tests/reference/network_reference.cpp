#include "reference/network_reference.hpp"

#include <cmath>
#include <random>
#include <string>

namespace pilekit {
namespace reference {

Vec linear(const Vec& x, int rows, const Tensor& W, const Tensor& b) {
  const int out = static_cast<int>(W.shape[0]), in = static_cast<int>(W.shape[1]);
  Vec y(static_cast<std::size_t>(rows) * out);
  for (int r = 0; r < rows; ++r)
    for (int o = 0; o < out; ++o) {
      double s = b.data.empty() ? 0.0 : b.data[o];
      for (int i = 0; i < in; ++i) s += static_cast<double>(W.data[o * in + i]) * x[r * in + i];
      y[r * out + o] = s;
    }
  return y;
}

Vec conv2d(const Vec& x, int C, int H, int W, const Tensor& w, const Tensor& b, int stride, int pad,
           int* oh, int* ow) {
  const int O = static_cast<int>(w.shape[0]), kh = static_cast<int>(w.shape[2]),
            kw = static_cast<int>(w.shape[3]);
  *oh = (H + 2 * pad - kh) / stride + 1;
  *ow = (W + 2 * pad - kw) / stride + 1;
  Vec y(static_cast<std::size_t>(O) * *oh * *ow);
  for (int o = 0; o < O; ++o)
    for (int i = 0; i < *oh; ++i)
      for (int j = 0; j < *ow; ++j) {
        double s = b.data.empty() ? 0.0 : b.data[o];
        for (int c = 0; c < C; ++c)
          for (int dy = 0; dy < kh; ++dy)
            for (int dx = 0; dx < kw; ++dx) {
              const int yy = i * stride - pad + dy, xx = j * stride - pad + dx;
              if (yy < 0 || yy >= H || xx < 0 || xx >= W) continue;
              s += static_cast<double>(w.data[((o * C + c) * kh + dy) * kw + dx]) *
                   x[(c * H + yy) * W + xx];
            }
        y[(o * *oh + i) * *ow + j] = s;
      }
  return y;
}

Vec pool2d(const Vec& x, int C, int H, int W, int k, int stride, int pad, bool max, int* oh,
           int* ow) {
  *oh = (H + 2 * pad - k) / stride + 1;
  *ow = (W + 2 * pad - k) / stride + 1;
  Vec y(static_cast<std::size_t>(C) * *oh * *ow);
  for (int c = 0; c < C; ++c)
    for (int i = 0; i < *oh; ++i)
      for (int j = 0; j < *ow; ++j) {
        double m = -INFINITY, s = 0;
        for (int dy = 0; dy < k; ++dy)
          for (int dx = 0; dx < k; ++dx) {
            const int yy = i * stride - pad + dy, xx = j * stride - pad + dx;
            if (yy < 0 || yy >= H || xx < 0 || xx >= W) continue;
            const double v = x[(c * H + yy) * W + xx];
            m = std::max(m, v);
            s += v;
          }
        y[(c * *oh + i) * *ow + j] = max ? m : s / (k * k);
      }
  return y;
}

Vec relu(Vec x) {
  for (double& v : x) v = v > 0 ? v : 0;
  return x;
}

Vec layer_norm(const Vec& x, int n, const Tensor& g, const Tensor& b, double eps) {
  Vec y(x.size());
  for (std::size_t r = 0; r < x.size() / n; ++r) {
    double mean = 0, var = 0;
    for (int i = 0; i < n; ++i) mean += x[r * n + i];
    mean /= n;
    for (int i = 0; i < n; ++i) var += (x[r * n + i] - mean) * (x[r * n + i] - mean);
    var /= n;
    for (int i = 0; i < n; ++i)
      y[r * n + i] = (x[r * n + i] - mean) / std::sqrt(var + eps) * g.data[i] + b.data[i];
  }
  return y;
}

Vec self_attention(const Vec& x, int L, int E, int heads, const std::vector<std::uint8_t>& mask,
                   const nn::AttentionWeights& w) {
  const Vec qkv = linear(x, L, w.in_proj_weight, w.in_proj_bias);
  const int d = E / heads;
  Vec att(static_cast<std::size_t>(L) * E, 0.0);
  for (int h = 0; h < heads; ++h)
    for (int i = 0; i < L; ++i) {
      std::vector<double> s(L, -INFINITY);
      double m = -INFINITY;
      for (int j = 0; j < L; ++j) {
        if (!mask.empty() && mask[j]) continue;
        double dot = 0;
        for (int c = 0; c < d; ++c)
          dot += qkv[i * 3 * E + h * d + c] * qkv[j * 3 * E + E + h * d + c];
        s[j] = dot / std::sqrt(static_cast<double>(d));
        m = std::max(m, s[j]);
      }
      double z = 0;
      for (int j = 0; j < L; ++j) z += s[j] == -INFINITY ? 0 : std::exp(s[j] - m);
      for (int j = 0; j < L; ++j) {
        if (s[j] == -INFINITY) continue;
        const double p = std::exp(s[j] - m) / z;
        for (int c = 0; c < d; ++c)
          att[i * E + h * d + c] += p * qkv[j * 3 * E + 2 * E + h * d + c];
      }
    }
  return linear(att, L, w.out_proj_weight, w.out_proj_bias);
}

Vec encoder_layer(const Vec& x, int L, int E, int heads, const std::vector<std::uint8_t>& mask,
                  const nn::EncoderLayerWeights& w) {
  Vec sa = self_attention(x, L, E, heads, mask, w.self_attn);
  for (std::size_t i = 0; i < sa.size(); ++i) sa[i] += x[i];
  const Vec y = layer_norm(sa, E, w.norm1_weight, w.norm1_bias, w.eps);
  const Vec h = relu(linear(y, L, w.linear1_weight, w.linear1_bias));
  Vec f = linear(h, L, w.linear2_weight, w.linear2_bias);
  for (std::size_t i = 0; i < f.size(); ++i) f[i] += y[i];
  return layer_norm(f, E, w.norm2_weight, w.norm2_bias, w.eps);
}

Vec encoder(const Vec& img, int C, const TensorDict& sd) {
  Vec x = img;
  int c = C, h = 128, w = 128, oh, ow;
  for (int l = 0; l < 6; ++l) {
    const Tensor& W = sd.at("encoder." + std::to_string(3 * l) + ".weight");
    x = relu(
        conv2d(x, c, h, w, W, sd.at("encoder." + std::to_string(3 * l) + ".bias"), 1, 1, &oh, &ow));
    c = static_cast<int>(W.shape[0]);
    const int k = l < 5 ? 2 : 4;
    x = pool2d(x, c, oh, ow, k, k, 0, l < 5, &h, &w);
  }
  return x;
}

Vec qnetwork(const TensorDict& sd, QNetworkVariant variant, const QObservation& ob,
             const float* action) {
  const int E = 32;
  const bool hm = variant != QNetworkVariant::kPoseOnly;
  const bool obj = variant != QNetworkVariant::kHeightmapOnly;
  Vec raw;
  if (hm) {
    const Vec img(ob.heightmap.begin(), ob.heightmap.end());
    raw = relu(linear(encoder(img, 2, sd), 1, sd.at("fc_raw.weight"), sd.at("fc_raw.bias")));
  }
  int L = 1;
  std::vector<std::uint8_t> mask;
  Vec tokens;
  if (obj) {
    L = 8;
    const int n = static_cast<int>(ob.num_objects());
    Vec in(8 * 56, 0.0);
    for (int i = 0; i < 8; ++i) {
      mask.push_back(i >= n);
      if (i >= n) continue;
      for (int k = 0; k < 50; ++k) in[i * 56 + k] = ob.objects[i * 50 + k];
      for (int k = 0; k < 6; ++k) in[i * 56 + 50 + k] = action[k];
    }
    tokens = relu(linear(in, 8, sd.at("fc_obj.weight"), sd.at("fc_obj.bias")));
  } else {
    const Vec a(action, action + 6);
    tokens = relu(linear(a, 1, sd.at("fc_act.weight"), sd.at("fc_act.bias")));
  }
  if (hm) {
    Vec cat(static_cast<std::size_t>(L) * 2 * E);
    for (int i = 0; i < L; ++i)
      for (int c = 0; c < E; ++c) {
        cat[i * 2 * E + c] = tokens[i * E + c];
        cat[i * 2 * E + E + c] = raw[c];
      }
    tokens = relu(linear(cat, L, sd.at("fc_fuse.weight"), sd.at("fc_fuse.bias")));
  }
  for (int l = 0; l < 4; ++l) {
    const auto w = nn::EncoderLayerWeights::from_state_dict(
        sd, "transformer.layers." + std::to_string(l) + ".", E, 64);
    tokens = encoder_layer(tokens, L, E, 4, mask, w);
  }
  Vec mean(E, 0.0);
  int count = 0;
  for (int i = 0; i < L; ++i) {
    if (!mask.empty() && mask[i]) continue;
    ++count;
    for (int c = 0; c < E; ++c) mean[c] += tokens[i * E + c];
  }
  for (double& v : mean) v /= count;
  return linear(mean, 1, sd.at("fc_q.weight"), sd.at("fc_q.bias"));
}

Vec scorer_row(const TensorDict& sd, bool pickable, const Vec& feature, const ScorerObject& o,
               const float* grasp, const float* pose) {
  Vec in(feature);
  in.insert(in.end(), o.values.begin(), o.values.end());
  in.insert(in.end(), grasp, grasp + 6);
  in.insert(in.end(), pose, pose + 7);
  Vec h = relu(linear(in, 1, sd.at("mlp.0.weight"), sd.at("mlp.0.bias")));
  h = relu(linear(h, 1, sd.at("mlp.2.weight"), sd.at("mlp.2.bias")));
  h = relu(linear(h, 1, sd.at("mlp.4.weight"), sd.at("mlp.4.bias")));
  auto sig = [](double v) { return 1.0 / (1.0 + std::exp(-v)); };
  if (pickable) {
    Vec y = linear(h, 1, sd.at("fc_pickable.weight"), sd.at("fc_pickable.bias"));
    return {sig(y[0])};
  }
  const Vec s = linear(h, 1, sd.at("fc_success.weight"), sd.at("fc_success.bias"));
  const Vec len = linear(h, 1, sd.at("fc_length.weight"), sd.at("fc_length.bias"));
  return {sig(s[0]), sig(s[1]), sig(s[2]), len[0]};
}

namespace {
struct Filler {
  std::mt19937 rng;
  TensorDict* sd;
  void add(const std::string& name, std::vector<std::int64_t> shape, double fan_in) {
    Tensor t(shape);
    const double a = 1.0 / std::sqrt(fan_in);
    std::uniform_real_distribution<float> u(static_cast<float>(-a), static_cast<float>(a));
    for (float& v : t.data) v = u(rng);
    (*sd)[name] = std::move(t);
  }
  void linear(const std::string& p, int out, int in) {
    add(p + ".weight", {out, in}, in);
    add(p + ".bias", {out}, in);
  }
  void norm(const std::string& p, int n) {
    Tensor g({n}), b({n});
    std::uniform_real_distribution<float> u(-0.2f, 0.2f);
    for (float& v : g.data) v = 1.0f + u(rng);
    for (float& v : b.data) v = u(rng);
    (*sd)[p + ".weight"] = g;
    (*sd)[p + ".bias"] = b;
  }
  void encoder(int C) {
    const int ch[6] = {4, 8, 16, 24, 32, 64};
    int c = C;
    for (int l = 0; l < 6; ++l) {
      add("encoder." + std::to_string(3 * l) + ".weight", {ch[l], c, 3, 3}, c * 9);
      add("encoder." + std::to_string(3 * l) + ".bias", {ch[l]}, c * 9);
      c = ch[l];
    }
  }
};
}  // namespace

TensorDict random_qnetwork(QNetworkVariant variant, unsigned seed) {
  TensorDict sd;
  Filler f{std::mt19937(seed), &sd};
  const bool hm = variant != QNetworkVariant::kPoseOnly;
  const bool obj = variant != QNetworkVariant::kHeightmapOnly;
  if (hm) {
    f.encoder(2);
    f.linear("fc_raw", 32, 64);
    f.linear("fc_fuse", 32, 64);
  }
  if (obj)
    f.linear("fc_obj", 32, 56);
  else
    f.linear("fc_act", 32, 6);
  for (int l = 0; l < 4; ++l) {
    const std::string p = "transformer.layers." + std::to_string(l) + ".";
    f.add(p + "self_attn.in_proj_weight", {96, 32}, 32);
    f.add(p + "self_attn.in_proj_bias", {96}, 32);
    f.linear(p + "self_attn.out_proj", 32, 32);
    f.linear(p + "linear1", 64, 32);
    f.linear(p + "linear2", 32, 64);
    f.norm(p + "norm1", 32);
    f.norm(p + "norm2", 32);
  }
  f.linear("fc_q", 2, 32);
  return sd;
}

TensorDict random_scorer(bool pickable, unsigned seed) {
  TensorDict sd;
  Filler f{std::mt19937(seed), &sd};
  f.encoder(1);
  f.linear("mlp.0", 128, 91);
  f.linear("mlp.2", 128, 128);
  f.linear("mlp.4", 128, 128);
  if (pickable) {
    f.linear("fc_pickable", 1, 128);
  } else {
    f.linear("fc_success", 3, 128);
    f.linear("fc_length", 1, 128);
  }
  return sd;
}

QObservation random_observation(int n, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0.0f, 0.3f), p(-0.3f, 0.3f);
  QObservation ob;
  ob.heightmap.resize(2 * 128 * 128);
  for (int i = 0; i < 128 * 128; ++i) {
    ob.heightmap[i] = u(rng);
    ob.heightmap[128 * 128 + i] = (rng() % 7 == 0) ? 1.0f : 0.0f;
  }
  for (int i = 0; i < n; ++i) {
    std::vector<float> o(50, 0.0f);
    o[rng() % 7] = 1.0f;
    for (int k = 7; k < 14; ++k) o[k] = p(rng);
    o[14] = i == 0 ? 1.0f : 0.0f;
    for (int k = 15; k < 50; ++k) o[k] = p(rng);
    ob.objects.insert(ob.objects.end(), o.begin(), o.end());
  }
  return ob;
}

}  // namespace reference
}  // namespace pilekit
