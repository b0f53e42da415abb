// The volume writers of every format (core/volume_io/): round trips bit for bit, files larger
// than one chunk, and the checked writes (no temporary left, failures name the file).
#include "tests/volume_fixtures.h"

namespace drrlab {
namespace {

using namespace volume_fixtures;

// ---------------------------------------------------------------------------------------------
// Writer round trips: data bit for bit, geometry to 1e-12 (NIfTI: its float32 header).

constexpr double kExact = 1e-12;
constexpr double kNiftiFloat = 1e-4;  // float32 srow: ~6e-8 relative on a 400 mm origin

void round_trip(const std::string& file_name,
                const std::function<void(const fs::path&, const Volume&)>& write, double tolerance,
                const std::string& format, std::vector<std::string> files, bool left_handed = false) {
  const fs::path dir = test::scratch_dir();
  const Volume v = random_volume({7, 5, 3}, 11, left_handed);
  write(dir / file_name, v);
  const Volume r = read_volume(dir / file_name);
  expect_same_geometry(v, r, tolerance);
  expect_same_data(v, r);
  EXPECT_EQ(r.format, format);
  EXPECT_EQ(r.stored_type, "float32");
  EXPECT_EQ(r.source, (dir / file_name).string());
  expect_folder_holds(dir, files);
}

TEST(RoundTrip, MetaImageMha) {
  round_trip("v.mha", [](const fs::path& p, const Volume& v) { write_metaimage(p, v); }, kExact, "metaimage",
             {"v.mha"});
}
TEST(RoundTrip, MetaImageMhaCompressed) {
  round_trip("v.mha", [](const fs::path& p, const Volume& v) { write_metaimage(p, v, true); }, kExact,
             "metaimage", {"v.mha"});
}
TEST(RoundTrip, MetaImageMhdRaw) {
  round_trip("v.mhd", [](const fs::path& p, const Volume& v) { write_metaimage(p, v); }, kExact, "metaimage",
             {"v.mhd", "v.raw"});
}
TEST(RoundTrip, MetaImageMhdCompressed) {
  round_trip("v.mhd", [](const fs::path& p, const Volume& v) { write_metaimage(p, v, true); }, kExact,
             "metaimage", {"v.mhd", "v.zraw"});
}
TEST(RoundTrip, NiftiNii) {
  round_trip("v.nii", [](const fs::path& p, const Volume& v) { write_nifti(p, v); }, kNiftiFloat, "nifti",
             {"v.nii"});
}
TEST(RoundTrip, NiftiNiiGz) {
  round_trip("v.nii.gz", [](const fs::path& p, const Volume& v) { write_nifti(p, v); }, kNiftiFloat, "nifti",
             {"v.nii.gz"});
}
TEST(RoundTrip, NiftiLeftHandedGrid) {
  round_trip(
      "v.nii.gz", [](const fs::path& p, const Volume& v) { write_nifti(p, v); }, kNiftiFloat, "nifti",
      {"v.nii.gz"}, true);
}
TEST(RoundTrip, NrrdRaw) {
  round_trip("v.nrrd", [](const fs::path& p, const Volume& v) { write_nrrd(p, v); }, kExact, "nrrd",
             {"v.nrrd"});
}
TEST(RoundTrip, NrrdGzip) {
  round_trip("v.nrrd", [](const fs::path& p, const Volume& v) { write_nrrd(p, v, true); }, kExact, "nrrd",
             {"v.nrrd"});
}
TEST(RoundTrip, NhdrDetachedRaw) {
  round_trip("v.nhdr", [](const fs::path& p, const Volume& v) { write_nrrd(p, v); }, kExact, "nrrd",
             {"v.nhdr", "v.raw"});
}
TEST(RoundTrip, NhdrDetachedGzip) {
  round_trip(
      "v.nhdr", [](const fs::path& p, const Volume& v) { write_nrrd(p, v, true); }, kExact, "nrrd",
      {"v.nhdr", "v.raw.gz"}, true);
}

// More than one 1 MiB chunk, in every writer and compressed reader path.
TEST(RoundTrip, VolumeLargerThanOneChunk) {
  const fs::path dir = test::scratch_dir();
  const Volume v = random_volume({130, 70, 41}, 5);  // 1.49 MB of float
  write_nifti(dir / "a.nii.gz", v);
  write_metaimage(dir / "b.mha", v, true);
  write_nrrd(dir / "c.nrrd", v, true);
  write_metaimage(dir / "d.mhd", v, false);
  for (const char* name : {"a.nii.gz", "b.mha", "c.nrrd", "d.mhd"}) {
    SCOPED_TRACE(name);
    const Volume r = read_volume(dir / name);
    expect_same_data(v, r);
    expect_same_geometry(v, r, std::string(name) == "a.nii.gz" ? kNiftiFloat : kExact);
  }
}

// The qform the NIfTI writer adds must say what the sform says (readers that prefer qform).
TEST(RoundTrip, NiftiQformAgreesWithSform) {
  const fs::path dir = test::scratch_dir();
  for (bool left_handed : {false, true}) {
    const Volume v = random_volume({4, 3, 2}, 9, left_handed);
    write_nifti(dir / "v.nii", v);
    Bytes file = read_bytes(dir / "v.nii");
    file[254] = 0;  // sform_code = 0: the reader falls back to the qform
    file[255] = 0;
    write_bytes(dir / "q.nii", file);
    const Volume r = read_volume(dir / "q.nii");
    expect_same_geometry(v, r, kNiftiFloat);
  }
}

TEST(Writers, OverwriteReplacesFileAndLeavesNoTemporary) {
  const fs::path dir = test::scratch_dir();
  write_nrrd(dir / "v.nrrd", random_volume({3, 3, 3}, 1));
  const Volume second = random_volume({2, 2, 2}, 2);
  write_nrrd(dir / "v.nrrd", second);
  expect_same_data(second, read_volume(dir / "v.nrrd"));
  expect_folder_holds(dir, {"v.nrrd"});
}

TEST(Writers, FailedRenameRemovesTemporaryAndNamesPath) {
  const fs::path dir = test::scratch_dir();
  fs::create_directories(dir / "v.nii");  // a folder where the file should go: rename must fail
  const Volume v = random_volume({2, 2, 2}, 1);
  EXPECT_TRUE(fails_with([&] { write_nifti(dir / "v.nii", v); }, dir / "v.nii", "rename failed"));
  EXPECT_TRUE(fs::is_empty(dir / "v.nii"));
  expect_folder_holds(dir, {"v.nii"});
}

TEST(Writers, MissingFolderNamesPath) {
  const fs::path dir = test::scratch_dir();
  const Volume v = random_volume({2, 2, 2}, 1);
  EXPECT_TRUE(fails_with([&] { write_metaimage(dir / "nope" / "v.mha", v); }, dir / "nope" / "v.mha",
                         "does not exist"));
  expect_folder_holds(dir, {});
}

TEST(Writers, RejectWrongExtensionAndInconsistentVolume) {
  const fs::path dir = test::scratch_dir();
  Volume v = random_volume({2, 2, 2}, 1);
  EXPECT_TRUE(fails_with([&] { write_nifti(dir / "v.mha", v); }, dir / "v.mha", ".nii"));
  EXPECT_TRUE(fails_with([&] { write_metaimage(dir / "v.nii", v); }, dir / "v.nii", ".mha"));
  EXPECT_TRUE(fails_with([&] { write_nrrd(dir / "v.raw", v); }, dir / "v.raw", ".nrrd"));
  v.data.pop_back();
  EXPECT_TRUE(fails_with([&] { write_nrrd(dir / "v.nrrd", v); }, dir / "v.nrrd", "7 values for 8 voxels"));
  expect_folder_holds(dir, {});
}

}  // namespace
}  // namespace drrlab
