// A note on stderr when a library ends the process from C (LIGGGHTS calls exit(1) on an input
// error), for the caller to arm around such a call. Plain C at exit: it runs after the Python
// interpreter may be gone, so it calls nothing of Python's.
#include <cstdio>
#include <cstdlib>
#include <cstring>

namespace {
char g_log[4096];
bool g_armed = false;
bool g_registered = false;

void note() {
  if (!g_armed) return;
  char line[2048], last[2048] = "";
  if (std::FILE* f = std::fopen(g_log, "r")) {
    while (std::fgets(line, sizeof line, f))
      if (std::strncmp(line, "ERROR", 5) == 0) std::snprintf(last, sizeof last, "%s", line);
    std::fclose(f);
  }
  size_t n = std::strlen(last);
  while (n && (last[n - 1] == '\n' || last[n - 1] == '\r')) last[--n] = '\0';
  std::fprintf(stderr, "cfddem: LIGGGHTS ended the process on an error%s%s (its log: %s)\n", n ? ": " : "", last,
               g_log);
}
}  // namespace

extern "C" void cfddem_exit_note_arm(const char* log) {
  std::snprintf(g_log, sizeof g_log, "%s", log);
  g_armed = true;
  if (!g_registered) g_registered = std::atexit(note) == 0;
}

extern "C" void cfddem_exit_note_disarm() { g_armed = false; }
