//! Child processes in their own process group, so a timeout or Ctrl-C kills a
//! program and everything it started (a `sh -c` pipeline), not just the shell.

use std::os::unix::process::CommandExt;
use std::process::{Child, Command};

/// Makes the child the leader of a new process group.
pub fn own_group(command: &mut Command) {
    command.process_group(0);
}

/// Kills the child's whole process group.
pub fn kill_group(child: &mut Child) {
    let Ok(pid) = i32::try_from(child.id()) else {
        let _ = child.kill();
        return;
    };
    // SAFETY: kill(2) with a negative pid signals a process group; it takes no
    // pointers and cannot violate memory safety. The group is our own child's.
    #[allow(unsafe_code)]
    unsafe {
        libc::kill(-pid, libc::SIGKILL);
    }
    let _ = child.kill();
}

/// Whether a process with this pid exists on this host.
pub fn is_alive(pid: u32) -> bool {
    let Ok(pid) = i32::try_from(pid) else {
        return false;
    };
    // SAFETY: kill(2) with signal 0 only checks for existence and permission.
    #[allow(unsafe_code)]
    let result = unsafe { libc::kill(pid, 0) };
    result == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}
