// drrlab bench transgraph: its report (app/bench/bench_transgraph.h): tables, CSV, plots.
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "app/bench/bench_transgraph.h"
#include "app/bench/bench_util.h"
#include "app/bench/plot.h"

namespace drrlab::cli::bench::transgraph {

namespace {

namespace fs = std::filesystem;

void print_main_table(const TransgraphBenchOptions& opt, const std::vector<Row>& rows) {
  std::printf(
      "\nTransgraph vs trilinear reference, AP %dx%d, %d random poses over +-%g mm / +-%g deg (times: "
      "medians over poses of the fastest of %d; errors: |TG - ref| / range of the reference channel over "
      "valid pixels; layouts: offset-major (default, tg*), naive (nv*), blocked (blk*), same values; nv/om = "
      "naive U "
      "time / offset-major U time)\n",
      opt.size, opt.size, opt.poses, opt.range_mm, opt.range_deg, opt.repeat);
  std::printf(
      "%-22s %-8s %-7s %6s %7s %7s %6s %7s %7s %7s %7s %7s %7s %7s %7s %7s %6s %7s %7s %8s %6s %8s %7s %7s "
      "%7s %7s  "
      "%s\n",
      "ct", "mult", "type", "ds_mm", "dc_mm", "MiB", "untrMiB", "build_s", "tgU_ms", "tgUd_ms", "nvU_ms",
      "nvUd_ms", "blkU_ms", "nv/om", "triUdms", "exactms", "xexact", "f32U_ms", "xexact32", "f32err",
      "xtriUd", "validmin", "Urms%", "Umax%", "dUrms%", "dUmax%", "note");
  for (const auto& r : rows) {
    std::printf(
        "%-22s %-8s %-7s %6s %7s %7.0f %6.0f %7s %7s %7s %7s %7s %7s %7s %7.1f %7.1f %7s %7s %7s %8s %6s %8s "
        "%7s %7s "
        "%7s %7s  %s\n",
        r.ct.c_str(), r.mult.label().c_str(), r.value_type.c_str(), fmt_or_dash("%.3g", r.ds_mm).c_str(),
        fmt_or_dash("%.4f", r.dc_mm).c_str(), r.mib, r.mib_untrimmed, fmt_or_dash("%.1f", r.build_s).c_str(),
        fmt_or_dash("%.2f", 1e3 * r.tg_u_s).c_str(), fmt_or_dash("%.2f", 1e3 * r.tg_d_s).c_str(),
        fmt_or_dash("%.2f", 1e3 * r.naive_u_s).c_str(), fmt_or_dash("%.2f", 1e3 * r.naive_d_s).c_str(),
        fmt_or_dash("%.2f", 1e3 * r.blocked_u_s).c_str(), fmt_or_dash("%.2f", r.naive_u_s / r.tg_u_s).c_str(),
        1e3 * r.tri_d_s, 1e3 * r.exact_s, fmt_or_dash("%.1f", r.exact_s / r.tg_u_s).c_str(),
        fmt_or_dash("%.3f", 1e3 * r.f32_u_s).c_str(), fmt_or_dash("%.1f", r.exact_s / r.f32_u_s).c_str(),
        fmt_or_dash("%.1e", r.f32_err).c_str(), fmt_or_dash("%.1f", r.tri_d_s / r.tg_d_s).c_str(),
        fmt_or_dash("%.4f", 100 * r.valid_min).c_str(), fmt_or_dash("%.3f", 100 * r.u_rms).c_str(),
        fmt_or_dash("%.2f", 100 * r.u_max).c_str(), fmt_or_dash("%.3f", 100 * r.worst_d_rms()).c_str(),
        fmt_or_dash("%.2f", 100 * r.worst_d_max()).c_str(), r.note.c_str());
  }
}

void print_channel_table(const std::vector<Row>& rows, const std::vector<std::string>& channels) {
  std::printf("\nPer derivative channel: rms%% / max%% of the channel's range\n%-22s %-8s %-7s", "ct", "mult",
              "type");
  for (const auto& n : channels) std::printf(" %15s", n.c_str());
  std::printf("\n");
  for (const auto& r : rows) {
    if (!r.built) continue;
    std::printf("%-22s %-8s %-7s", r.ct.c_str(), r.mult.label().c_str(), r.value_type.c_str());
    for (size_t n = 0; n < r.d_rms.size(); ++n)
      std::printf(
          " %15s",
          (fmt_or_dash("%.3f", 100 * r.d_rms[n]) + " / " + fmt_or_dash("%.2f", 100 * r.d_max[n])).c_str());
    std::printf("\n");
  }
}

// The figures, per built Transgraph.
void print_targets(const std::vector<Row>& rows) {
  std::printf(
      "\nTargets: U < 5 ms, U+d < 15 ms, >= 20x exact (U, render.precision float32), U rms < 0.5%%, dU rms < "
      "2%%, "
      "<= 200 MB (1e6 bytes), every pixel valid at every pose\n");
  for (const auto& r : rows) {
    if (!r.built) continue;
    auto mark = [](bool ok) { return ok ? "yes" : "NO"; };
    std::printf(
        "%-22s %-8s %-7s  U<5ms %-3s  Ud<15ms %-3s  20x %-3s  Urms %-3s  dUrms %-3s  200MB %-3s  valid "
        "%-3s\n",
        r.ct.c_str(), r.mult.label().c_str(), r.value_type.c_str(), mark(r.tg_u_s < 5e-3),
        mark(r.tg_d_s < 15e-3), mark(r.exact_s / r.f32_u_s >= 20), mark(r.u_rms < 5e-3),
        mark(r.worst_d_rms() < 2e-2), mark(r.mib * 1024 * 1024 <= 200e6), mark(r.valid_min == 1.0));
  }
}

}  // namespace

void print_tables(const TransgraphBenchOptions& opt, const std::vector<Row>& rows,
                  const std::vector<std::string>& channels) {
  print_main_table(opt, rows);
  print_channel_table(rows, channels);
  print_targets(rows);
}

void write_csv(const fs::path& path, const std::vector<Row>& rows, const std::vector<std::string>& channels) {
  std::string header =
      "ct,spacing_mult,value_type,ds_mm,dc_mm,samples,memory_mib,memory_untrimmed_mib,build_s,tg_U_s,"
      "tg_U_deriv_s,naive_layout_U_s,naive_layout_U_deriv_s,blocked_layout_U_s,float32_U_s,speedup32_vs_"
      "exact,"
      "speedup32_vs_exact_per_round,"
      "float32_max_diff_rel_range,float32_valid_diff_fraction,float32_block_path_share,trilinear_U_s,"
      "trilinear_U_deriv_s,exact_U_s,speedup_vs_exact,speedup_deriv_vs_trilinear,valid_fraction,"
      "valid_fraction_min,U_rms_rel_range,"
      "U_max_rel_range";
  for (const auto& n : channels) header += "," + n + "_rms_rel_range," + n + "_max_rel_range";
  header += ",note";
  bench::Csv csv(header);
  const char* const g6 = "%.6g";
  for (const auto& r : rows) {
    csv.cell(r.ct)
        .cell(r.mult.label())
        .cell(r.value_type)
        .number(r.ds_mm, g6)
        .number(r.dc_mm, g6)
        .cell(r.samples);
    for (double v : {r.mib, r.mib_untrimmed, r.build_s, r.tg_u_s, r.tg_d_s, r.naive_u_s, r.naive_d_s,
                     r.blocked_u_s, r.f32_u_s, r.exact_s / r.f32_u_s})
      csv.number(v, g6);
    std::string per_round;
    for (size_t q = 0; q < r.f32_round_ratio.size(); ++q) {
      if (q) per_round += ';';
      per_round += bench::csv_number(r.f32_round_ratio[q], g6);
    }
    csv.cell(per_round);
    for (double v : {r.f32_err, r.f32_valid_diff, r.f32_block_share, r.tri_u_s, r.tri_d_s, r.exact_s,
                     r.exact_s / r.tg_u_s, r.tri_d_s / r.tg_d_s, r.valid, r.valid_min, r.u_rms, r.u_max})
      csv.number(v, g6);
    for (size_t n = 0; n < channels.size(); ++n)
      csv.cell(n < r.d_rms.size() ? bench::csv_number(r.d_rms[n], g6) : "")
          .cell(n < r.d_max.size() ? bench::csv_number(r.d_max[n], g6) : "");
    csv.cell(r.note);
    csv.end_row();
  }
  csv.write(path);
}

void write_plots(const TransgraphBenchOptions& opt, const std::vector<Row>& rows,
                 const fs::path& vs_memory_png, const fs::path& vs_time_png) {
  std::vector<Series> vs_mem, vs_time;
  for (const std::string& ct : {bench::ct_name(bench::kSharedCts[0]), bench::ct_name(bench::kSharedCts[1]),
                                std::string(bench::kPhantomName)}) {
    const std::string tag = bench::ct_tag(ct);
    Series mu_{tag + " U", {}, {}, {}, true}, md{tag + " worst dU/d*", {}, {}, {}, true};
    Series tu{tag + " U", {}, {}, {}, true}, td{tag + " worst dU/d*", {}, {}, {}, true};
    Series t32{tag + " U (f32)", {}, {}, {}, true};
    for (const auto& r : rows) {
      if (r.ct != ct || !r.built) continue;
      const std::string label = r.mult.label() + (r.value_type == "float32" ? "" : " " + r.value_type);
      mu_.x.push_back(r.mib), mu_.y.push_back(r.u_rms), mu_.point_labels.push_back(label);
      md.x.push_back(r.mib), md.y.push_back(r.worst_d_rms()), md.point_labels.push_back(label);
      tu.x.push_back(1e3 * r.tg_u_s), tu.y.push_back(r.u_rms), tu.point_labels.push_back(label);
      td.x.push_back(1e3 * r.tg_d_s), td.y.push_back(r.worst_d_rms()), td.point_labels.push_back(label);
      if (std::isfinite(r.f32_u_s))  // its U error: the float64 lookup's plus at most f32err
        t32.x.push_back(1e3 * r.f32_u_s), t32.y.push_back(r.u_rms + r.f32_err),
            t32.point_labels.push_back(label);
    }
    if (mu_.x.empty()) continue;
    vs_mem.push_back(mu_), vs_mem.push_back(md);
    vs_time.push_back(tu), vs_time.push_back(td);
    if (!t32.x.empty()) vs_time.push_back(t32);
  }
  const std::string what = "Transgraph, AP " + std::to_string(opt.size) + "x" + std::to_string(opt.size) +
                           ", " + std::to_string(opt.poses) + " poses over +-" +
                           fmt_or_dash("%g", opt.range_mm) + " mm / +-" + fmt_or_dash("%g", opt.range_deg) +
                           " deg";
  write_plot_png(vs_memory_png, what + ": error vs memory", "memory (MiB)",
                 "RMS error / range of the reference channel", vs_mem, true, true);
  write_plot_png(vs_time_png, what + ": error vs render time",
                 "render time (ms): U-only render for U, U + derivatives render for dU/d*",
                 "RMS error / range of the reference channel", vs_time, true, true);
}

}  // namespace drrlab::cli::bench::transgraph
