// drrlab compare A.exr B.exr: per-channel differences (B is the reference).
#include <cmath>
#include <cstdio>

#include "app/commands.h"
#include "core/error.h"
#include "core/image.h"

namespace drrlab::cli {

void add_compare_command(CLI::App& app, Common& common) {
  auto* cmd =
      app.add_subcommand("compare", "Compare two EXR files channel by channel (the second is the reference)");
  struct Args {
    std::string a, b, diff_exr, diff_png;
    std::string png_channel = "U";
    double tolerance = -1;
    std::vector<std::string> channels;
  };
  auto args = std::make_shared<Args>();
  cmd->add_option("a", args->a, "EXR under test")->required();
  cmd->add_option("b", args->b, "reference EXR")->required();
  cmd->add_option("--diff", args->diff_exr, "write the difference A - B of every channel as an EXR");
  cmd->add_option("--diff-png", args->diff_png, "write |A - B| of one channel (first part) as a PNG");
  cmd->add_option("--png-channel", args->png_channel, "channel for --diff-png (default U)");
  cmd->add_option("--channels", args->channels,
                  "compare only these channels (comma separated), e.g. U when A also has a valid channel")
      ->delimiter(',');
  cmd->add_option("--tolerance", args->tolerance,
                  "exit with status 2 when any channel's max relative error (to max |B|) exceeds this");
  cmd->callback([&common, args] {
    const auto guard = apply_common(common);
    auto a = read_exr(args->a);
    auto b = read_exr(args->b);
    if (!args->channels.empty()) {
      // Keep only the named channels (each must exist in both files).
      for (auto* parts : {&a, &b})
        for (auto& part : *parts) {
          Image kept(part.image.width, part.image.height);
          for (const auto& name : args->channels) kept.add_channel(name) = part.image.channel(name);
          part.image = std::move(kept);
        }
    }
    const auto diffs = compare_images(a, b);
    std::printf("%-10s %-10s %12s %12s %12s %12s %12s %12s %9s\n", "part", "channel", "max_abs", "rms_abs",
                "max_rel", "rms_rel", "max_relpx", "rms_relpx", "nonfinite");
    bool over = false;
    for (const auto& d : diffs) {
      std::printf("%-10s %-10s %12.4e %12.4e %12.4e %12.4e %12.4e %12.4e %9lld\n", d.part.c_str(),
                  d.channel.c_str(), d.max_abs, d.rms_abs, d.max_rel, d.rms_rel, d.max_rel_pixel,
                  d.rms_rel_pixel, static_cast<long long>(d.nonfinite));
      if (args->tolerance >= 0 && !(d.max_rel <= args->tolerance && d.nonfinite == 0)) over = true;
    }
    std::printf(
        "(relative: max_rel/rms_rel to max |reference| of the channel; *_relpx per pixel |a-b|/|b| where "
        "|b| > 1e-6 max |b|)\n");
    if (!args->diff_exr.empty()) {
      std::vector<ExrPart> parts;
      for (const auto& pa : a) {
        const ExrPart* pb = nullptr;
        for (const auto& x : b)
          if (x.name == pa.name) pb = &x;
        ExrPart d;
        d.name = pa.name;
        d.image = Image(pa.image.width, pa.image.height);
        for (size_t c = 0; c < pa.image.names.size(); ++c) {
          auto& out = d.image.add_channel(pa.image.names[c]);
          const auto& ref = pb->image.channel(pa.image.names[c]);
          for (size_t n = 0; n < out.size(); ++n) out[n] = pa.image.channels[c][n] - ref[n];
        }
        d.attributes["drrlab.compare"] = args->a + " - " + args->b;
        parts.push_back(std::move(d));
      }
      write_exr(args->diff_exr, parts);
      std::printf("wrote %s\n", args->diff_exr.c_str());
    }
    if (!args->diff_png.empty()) {
      const auto& va = a.front().image.channel(args->png_channel);
      const auto& vb = b.front().image.channel(args->png_channel);
      std::vector<double> d(va.size());
      for (size_t n = 0; n < d.size(); ++n) d[n] = std::abs(va[n] - vb[n]);
      write_png_preview(args->diff_png, d, a.front().image.width, a.front().image.height);
      std::printf("wrote %s (|A - B| of %s, black 0 to white max)\n", args->diff_png.c_str(),
                  args->png_channel.c_str());
    }
    if (over) {
      std::fprintf(stderr, "drrlab: compare: max relative error above tolerance %g\n", args->tolerance);
      std::exit(2);
    }
  });
}

}  // namespace drrlab::cli
