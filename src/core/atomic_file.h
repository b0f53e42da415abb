// drrlab: the one way a file is written. A file appears whole or not at all.
//
// Bytes go to a hidden, unique sibling of the target (same folder, so the rename cannot cross
// file systems). commit() refuses to rename unless every byte intended reached the file:
//   - every write() was accepted whole by the kernel (short writes are retried; ENOSPC, EFBIG,
//     EIO become errors),
//   - the byte count written equals `expected_bytes` when the caller knows it (a format whose
//     header states its size passes it),
//   - fsync succeeded (the bytes are on the disk, not only in the page cache),
//   - the file's size on disk (fstat) equals the byte count written,
//   - close() succeeded (network file systems report a full disk there),
//   - an optional verify(temp) callback, which re-reads the temporary (the Transgraph writer
//     re-parses its header and checks its checksum), returned without throwing.
// Anything short of that removes the temporary and throws drrlab::Error naming the target:
// one line, and no file at the target's name is created or replaced.
//
// Libraries that write by file name (OpenEXR, OpenCV) encode into memory first and hand the
// bytes to write(), so their output is checked the same way.
#pragma once

#include <cstddef>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

namespace drrlab {

class AtomicFile {
 public:
  // `what` names the kind of file in messages ("EXR", "Transgraph file", "CSV").
  AtomicFile(const std::filesystem::path& target, std::string what);
  ~AtomicFile();  // removes the temporary unless committed
  AtomicFile(const AtomicFile&) = delete;
  AtomicFile& operator=(const AtomicFile&) = delete;

  void write(const void* data, size_t n);
  void write(std::string_view bytes) { write(bytes.data(), bytes.size()); }
  uint64_t bytes_written() const { return written_ + buffered_; }
  const std::filesystem::path& target() const { return target_; }

  using Verify = std::function<void(const std::filesystem::path& temp)>;
  // Checks (see the header comment) and renames. Equivalent to close() then rename().
  void commit(std::optional<uint64_t> expected_bytes = std::nullopt, const Verify& verify = {});
  // The two halves, so that several files can be checked before any of them appears.
  void close(std::optional<uint64_t> expected_bytes = std::nullopt, const Verify& verify = {});
  void rename();

 private:
  void flush();
  void write_through(const char* data, size_t n);  // straight to the file, retrying short writes
  [[noreturn]] void fail_here(const std::string& why);

  std::filesystem::path target_, temp_;
  std::string what_;
  int fd_ = -1;
  // 1 MiB, not zero-filled; a write of 64 KiB or more with nothing buffered bypasses it (one write()).
  std::unique_ptr<char[]> buffer_;
  size_t buffered_ = 0;
  uint64_t written_ = 0;
  bool closed_ = false, committed_ = false, failed_ = false;
};

// Writes `bytes` as the whole file `target` (text files, CSV, encoded images).
void write_file_atomically(const std::filesystem::path& target, std::string_view bytes,
                           const std::string& what);

// A hidden, unique sibling of `target` (same folder, so a rename cannot cross file systems): the
// pid, a per-process counter and a random word. AtomicFile's temporary, and other scratch files
// that belong beside a target (the MetaImage writer's compressed staging).
std::filesystem::path temp_path_beside(const std::filesystem::path& target);

// Fails naming `target` unless its folder exists. Commands call it before any long work (a build,
// a merge), and AtomicFile again when it opens.
void check_output_folder(const std::filesystem::path& target);

}  // namespace drrlab
