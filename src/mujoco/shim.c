// shim.c: guarded entry points into MuJoCo 2.2.2.
// MuJoCo reports fatal errors through mju_user_error and, without a handler, calls exit().
// Each guarded call below sets a thread-local jump buffer; the error handler copies the
// message and longjmps back, so the call returns an error code instead of ending the process.
// After a longjmp the mjData involved may be inconsistent: the Rust side marks it poisoned.
#include <setjmp.h>
#include <string.h>
#include <mujoco/mujoco.h>

#define CV_MSG_LEN 1024

static _Thread_local jmp_buf cv_jmp;
static _Thread_local int cv_armed = 0;
static _Thread_local char cv_error_msg[CV_MSG_LEN];
static _Thread_local char cv_warning_msg[CV_MSG_LEN];
static _Thread_local int cv_warning_count = 0;

static void cv_error_handler(const char* msg) {
  strncpy(cv_error_msg, msg ? msg : "(no message)", CV_MSG_LEN - 1);
  cv_error_msg[CV_MSG_LEN - 1] = 0;
  if (cv_armed) {
    cv_armed = 0;
    longjmp(cv_jmp, 1);
  }
  // An unguarded call raised an error: there is nowhere safe to return to. This is a bug in
  // the wrapper (every MuJoCo call that can raise must go through a cv_ function).
  // Returning would continue inside MuJoCo with corrupt state, so abort loudly instead.
  __builtin_trap();
}

static void cv_warning_handler(const char* msg) {
  strncpy(cv_warning_msg, msg ? msg : "(no message)", CV_MSG_LEN - 1);
  cv_warning_msg[CV_MSG_LEN - 1] = 0;
  cv_warning_count++;
}

void cv_install_handlers(void) {
  mju_user_error = cv_error_handler;
  mju_user_warning = cv_warning_handler;
}

const char* cv_last_error(void) { return cv_error_msg; }
const char* cv_last_warning(void) { return cv_warning_msg; }
int cv_warning_counter(void) { return cv_warning_count; }

#define CV_GUARD(body)            \
  do {                            \
    cv_error_msg[0] = 0;          \
    if (setjmp(cv_jmp) != 0) {    \
      return 1;                   \
    }                             \
    cv_armed = 1;                 \
    body;                         \
    cv_armed = 0;                 \
    return 0;                     \
  } while (0)

int cv_step(const mjModel* m, mjData* d) { CV_GUARD(mj_step(m, d)); }
int cv_step1(const mjModel* m, mjData* d) { CV_GUARD(mj_step1(m, d)); }
int cv_step2(const mjModel* m, mjData* d) { CV_GUARD(mj_step2(m, d)); }
int cv_forward(const mjModel* m, mjData* d) { CV_GUARD(mj_forward(m, d)); }
int cv_kinematics(const mjModel* m, mjData* d) { CV_GUARD(mj_kinematics(m, d); mj_comPos(m, d)); }
int cv_reset_data(const mjModel* m, mjData* d) { CV_GUARD(mj_resetData(m, d)); }
int cv_make_data(const mjModel* m, mjData** out) { CV_GUARD(*out = mj_makeData(m)); }
int cv_load_xml(const char* filename, const mjVFS* vfs, char* err, int err_sz, mjModel** out) {
  CV_GUARD(*out = mj_loadXML(filename, vfs, err, err_sz));
}
int cv_jac_site(const mjModel* m, const mjData* d, mjtNum* jacp, mjtNum* jacr, int site) {
  CV_GUARD(mj_jacSite(m, d, jacp, jacr, site));
}
int cv_ray(const mjModel* m, const mjData* d, const mjtNum pnt[3], const mjtNum vec[3],
           const mjtByte* geomgroup, mjtByte flg_static, int bodyexclude, int geomid[1],
           mjtNum* dist) {
  CV_GUARD(*dist = mj_ray(m, d, pnt, vec, geomgroup, flg_static, bodyexclude, geomid));
}
int cv_contact_force(const mjModel* m, const mjData* d, int id, mjtNum result[6]) {
  CV_GUARD(mj_contactForce(m, d, id, result));
}
int cv_save_last_xml(const char* filename, const mjModel* m, char* err, int err_sz, int* ok) {
  CV_GUARD(*ok = mj_saveLastXML(filename, m, err, err_sz));
}
