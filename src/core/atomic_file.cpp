#include "core/atomic_file.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cstring>
#include <random>

#include "core/error.h"

namespace drrlab {

namespace fs = std::filesystem;

namespace {

constexpr size_t kBufferBytes = size_t{1} << 20;
// A piece at least this large, with nothing buffered before it, is written as it is: a file encoded in
// memory (EXR, PNG, CSV) reaches the kernel in one write(), without a copy.
constexpr size_t kWriteThroughBytes = size_t{64} << 10;

std::string errno_text(int e) { return std::strerror(e); }

}  // namespace

// The name is shortened so that a target name near NAME_MAX still has a sibling the file system
// accepts.
fs::path temp_path_beside(const fs::path& target) {
  static std::atomic<unsigned> counter{0};
  std::random_device random;
  char unique[64];
  std::snprintf(unique, sizeof unique, ".tmp%ld-%u-%08x", static_cast<long>(::getpid()), counter++,
                static_cast<unsigned>(random()));
  constexpr size_t kNameMax = 255;
  const std::string base = target.filename().string();
  const size_t room = kNameMax - std::min(kNameMax, 1 + std::strlen(unique));
  std::string name = ".";  // appended piecewise: GCC 12's false -Wrestrict on "." + std::string
  name += base.substr(0, room);
  name += unique;
  return (target.has_parent_path() ? target.parent_path() : fs::path()) / name;
}

void check_output_folder(const fs::path& target) {
  if (!target.has_filename()) fail(target.string(), "cannot write: no file name");
  const fs::path folder = target.has_parent_path() ? target.parent_path() : fs::path(".");
  std::error_code ec;
  const fs::file_status st = fs::status(folder, ec);
  if (!fs::exists(st)) fail(target.string(), "cannot write: folder " + folder.string() + " does not exist");
  if (!fs::is_directory(st)) fail(target.string(), "cannot write: " + folder.string() + " is not a folder");
}

AtomicFile::AtomicFile(const fs::path& target, std::string what) : target_(target), what_(std::move(what)) {
  check_output_folder(target_);
  temp_ = temp_path_beside(target_);
  // Before the file exists: a failed allocation leaves nothing behind. Not zero-filled: a page is only
  // touched when a write uses it (zeroing 1 MiB per file, and its page faults, cost more than the write).
  buffer_.reset(new char[kBufferBytes]);
  fd_ = ::open(temp_.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0666);
  if (fd_ < 0)
    fail(target_.string(),
         "cannot write the " + what_ + ": cannot create a file in its folder: " + errno_text(errno));
}

AtomicFile::~AtomicFile() {
  if (fd_ >= 0) ::close(fd_);
  if (!committed_) {
    std::error_code ec;
    fs::remove(temp_, ec);
  }
}

void AtomicFile::fail_here(const std::string& why) {
  failed_ = true;
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
  std::error_code ec;
  fs::remove(temp_, ec);
  fail(target_.string(), "cannot write the " + what_ + ": " + why + " (no file written)");
}

void AtomicFile::write_through(const char* data, size_t n) {
  size_t done = 0;
  while (done < n) {
    const ssize_t m = ::write(fd_, data + done, n - done);
    if (m < 0 && errno == EINTR) continue;
    if (m < 0) fail_here(errno_text(errno) + " after " + std::to_string(written_ + done) + " bytes");
    if (m == 0) fail_here("the file system accepted no more bytes after " + std::to_string(written_ + done));
    done += static_cast<size_t>(m);
  }
  written_ += n;
}

void AtomicFile::flush() {
  write_through(buffer_.get(), buffered_);
  buffered_ = 0;
}

void AtomicFile::write(const void* data, size_t n) {
  DRRLAB_CHECK(!closed_ && !failed_, "AtomicFile::write after close or a failure");
  const auto* p = static_cast<const char*>(data);
  while (n > 0) {
    if (buffered_ == 0 && n >= kWriteThroughBytes) {
      write_through(p, n);
      return;
    }
    const size_t m = std::min(n, kBufferBytes - buffered_);
    std::memcpy(buffer_.get() + buffered_, p, m);
    buffered_ += m;
    p += m;
    n -= m;
    if (buffered_ == kBufferBytes) flush();
  }
}

void AtomicFile::close(std::optional<uint64_t> expected_bytes, const Verify& verify) {
  DRRLAB_CHECK(!closed_ && !failed_, "AtomicFile::close twice or after a failure");
  flush();
  buffer_.reset();
  if (expected_bytes && *expected_bytes != written_)
    fail_here("wrote " + std::to_string(written_) + " bytes but the file should have " +
              std::to_string(*expected_bytes));
  // On the disk, not only in the page cache: a rename must never publish data that a crash (or a
  // write error reported only at write-back, EIO or ENOSPC on a network file system) can lose.
  int synced;
  do synced = ::fsync(fd_);
  while (synced != 0 && errno == EINTR);
  if (synced != 0) fail_here("fsync failed: " + errno_text(errno));
  struct stat sb {};
  if (::fstat(fd_, &sb) != 0) fail_here("cannot stat the written file: " + errno_text(errno));
  if (static_cast<uint64_t>(sb.st_size) != written_)
    fail_here("the file on disk has " + std::to_string(sb.st_size) + " bytes, " + std::to_string(written_) +
              " were written");
  const int rc = ::close(fd_);
  fd_ = -1;
  if (rc != 0) fail_here("closing failed: " + errno_text(errno));
  closed_ = true;
  if (verify) {
    try {
      verify(temp_);
    } catch (const std::exception& e) {
      std::string why = e.what();
      // The check names the temporary; the user knows the target.
      for (size_t at; (at = why.find(temp_.string())) != std::string::npos;)
        why.replace(at, temp_.string().size(), "the written file");
      fail_here("the written file does not read back: " + why);
    }
  }
}

void AtomicFile::rename() {
  DRRLAB_CHECK(!failed_, "AtomicFile::rename after a failure");
  if (!closed_) close();
  std::error_code ec;
  fs::rename(temp_, target_, ec);
  if (ec) fail_here("rename failed: " + ec.message());
  committed_ = true;
}

void AtomicFile::commit(std::optional<uint64_t> expected_bytes, const Verify& verify) {
  close(expected_bytes, verify);
  rename();
}

void write_file_atomically(const fs::path& target, std::string_view bytes, const std::string& what) {
  AtomicFile out(target, what);
  out.write(bytes);
  out.commit(bytes.size());
}

}  // namespace drrlab
