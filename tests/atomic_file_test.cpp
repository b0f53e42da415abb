// The one checked file writer (core/atomic_file.h): a file appears whole or not at all, and a
// write that fails part-way (file-size limit, full disk) leaves no file and says so in one line.
// Stiff cases: a write refused by the kernel part-way (RLIMIT_FSIZE gives EFBIG after N bytes),
// a short count against the size a format expects, a read-back check that fails, a target
// folder that does not exist, a target that is a folder, and an existing file that a failed
// write must leave untouched.
#include "core/atomic_file.h"

#include <gtest/gtest.h>
#include <sys/resource.h>

#include <csignal>
#include <filesystem>
#include <string>

#include "core/error.h"
#include "tests/test_util.h"

namespace drrlab {
namespace {

namespace fs = std::filesystem;

using test::folder_entries;  // sorted names in a folder

template <class F>
std::string error_of(F f) {
  try {
    f();
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

// Lowers this process's file-size limit (soft limit only, so it can be raised back) while alive;
// writes past it fail with EFBIG (SIGXFSZ is ignored, as the CLI does).
class FileSizeLimit {
 public:
  explicit FileSizeLimit(rlim_t bytes) {
    getrlimit(RLIMIT_FSIZE, &saved_);
    old_handler_ = std::signal(SIGXFSZ, SIG_IGN);
    rlimit lower = saved_;
    lower.rlim_cur = bytes;
    ok_ = setrlimit(RLIMIT_FSIZE, &lower) == 0;
  }
  ~FileSizeLimit() {
    setrlimit(RLIMIT_FSIZE, &saved_);
    std::signal(SIGXFSZ, old_handler_);
  }
  bool ok() const { return ok_; }

 private:
  rlimit saved_{};
  void (*old_handler_)(int) = nullptr;
  bool ok_ = false;
};

std::string pattern(size_t n) {
  std::string s(n, '\0');
  for (size_t i = 0; i < n; ++i) s[i] = static_cast<char>((i * 2654435761u) >> 13);
  return s;
}

TEST(AtomicFile, WritesTheWholeFileAndLeavesNoTemporary) {
  const fs::path dir = test::scratch_dir();
  // Sizes around the 1 MiB buffer and at the tens of MB that a Transgraph table has.
  for (const size_t n : {size_t{0}, size_t{1}, size_t{1} << 20, (size_t{1} << 20) + 7, size_t{48} << 20}) {
    const std::string bytes = pattern(n);
    const fs::path target = dir / "out.bin";
    fs::remove(target);
    AtomicFile out(target, "test file");
    // Written in uneven pieces, as the format writers do.
    for (size_t at = 0; at < n;) {
      const size_t m = std::min(n - at, size_t{3} + (at % 100003));
      out.write(bytes.data() + at, m);
      at += m;
    }
    EXPECT_EQ(out.bytes_written(), n);
    EXPECT_FALSE(fs::exists(target)) << "visible before commit";
    out.commit(n);
    EXPECT_EQ(fs::file_size(target), n);
    EXPECT_TRUE(test::read_text(target) == bytes) << n;
    EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"out.bin"});
  }
}

TEST(AtomicFile, AFileSizeLimitPartWayLeavesNoFileAndKeepsTheOldOne) {
  const fs::path dir = test::scratch_dir();
  const fs::path target = dir / "table.tg";
  test::write_text(target, "the previous file");
  const std::string bytes = pattern(size_t{24} << 20);
  std::string msg;
  {
    FileSizeLimit limit(size_t{5} << 20);
    ASSERT_TRUE(limit.ok());
    msg = error_of([&] {
      AtomicFile out(target, "Transgraph file");
      out.write(bytes);
      out.commit(bytes.size());
    });
  }
  EXPECT_NE(msg.find(target.string()), std::string::npos) << msg;
  EXPECT_NE(msg.find("File too large"), std::string::npos) << msg;
  EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
  EXPECT_EQ(test::read_text(target), "the previous file");  // untouched
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"table.tg"});
  // write_file_atomically, used by every text, CSV and PNG writer, the same way.
  {
    FileSizeLimit limit(4096);
    ASSERT_TRUE(limit.ok());
    msg = error_of([&] { write_file_atomically(dir / "a.csv", bytes.substr(0, 100000), "CSV"); });
  }
  EXPECT_NE(msg.find("a.csv: cannot write the CSV"), std::string::npos) << msg;
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"table.tg"});
}

TEST(AtomicFile, ACountShortOfTheExpectedSizeIsRefused) {
  const fs::path dir = test::scratch_dir();
  const std::string msg = error_of([&] {
    AtomicFile out(dir / "short.tg", "Transgraph file");
    out.write(pattern(1000));
    out.commit(46023816);
  });
  EXPECT_NE(msg.find("wrote 1000 bytes but the file should have 46023816"), std::string::npos) << msg;
  EXPECT_TRUE(folder_entries(dir).empty());
}

TEST(AtomicFile, AFailedReadBackIsRefusedNamingTheTargetNotTheTemporary) {
  const fs::path dir = test::scratch_dir();
  fs::path seen;
  const std::string msg = error_of([&] {
    AtomicFile out(dir / "x.tg", "Transgraph file");
    out.write(pattern(100));
    out.commit(100, [&](const fs::path& temp) {
      seen = temp;
      EXPECT_EQ(fs::file_size(temp), 100u);  // closed and complete when checked
      fail(temp.string(), "corrupt header");
    });
  });
  EXPECT_NE(
      msg.find((dir / "x.tg").string() + ": cannot write the Transgraph file: the written file does not "
                                         "read back"),
      std::string::npos)
      << msg;
  EXPECT_EQ(msg.find(seen.filename().string()), std::string::npos) << msg;
  EXPECT_TRUE(folder_entries(dir).empty());
}

TEST(AtomicFile, BadTargetsAreRefusedBeforeAnyByte) {
  const fs::path dir = test::scratch_dir();
  std::string msg = error_of([&] { AtomicFile(dir / "no" / "such" / "x.exr", "EXR"); });
  EXPECT_NE(msg.find("does not exist"), std::string::npos) << msg;
  fs::create_directories(dir / "taken.exr");
  msg = error_of([&] { write_file_atomically(dir / "taken.exr", "abc", "EXR"); });
  EXPECT_NE(msg.find("rename failed"), std::string::npos) << msg;
  EXPECT_EQ(folder_entries(dir), std::vector<std::string>{"taken.exr"});
  EXPECT_TRUE(fs::is_directory(dir / "taken.exr"));
}

// After a failure the writer refuses to go on (no spin, no write to a closed descriptor).
TEST(AtomicFile, AFailedWriterRefusesFurtherUse) {
  const fs::path dir = test::scratch_dir();
  AtomicFile out(dir / "x.bin", "file");
  out.write(pattern(100));
  EXPECT_FALSE(error_of([&] { out.commit(99); }).empty());  // a short count: failed
  EXPECT_NE(error_of([&] { out.write(pattern(10)); }).find("after close or a failure"), std::string::npos);
  EXPECT_NE(error_of([&] { out.rename(); }).find("after a failure"), std::string::npos);
  EXPECT_TRUE(folder_entries(dir).empty());
}

TEST(AtomicFile, AnAbandonedWriterRemovesItsTemporary) {
  const fs::path dir = test::scratch_dir();
  {
    AtomicFile out(dir / "never.bin", "file");
    out.write(pattern(size_t{3} << 20));
  }
  EXPECT_TRUE(folder_entries(dir).empty());
}

}  // namespace
}  // namespace drrlab
