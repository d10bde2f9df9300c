#!/bin/sh
# shellcheck shell=sh
#
# PID 1 of the throwaway VM started by run-in-qemu.sh (runs under busybox sh).
#
# It loads the kernel modules listed in /etc/modules.load, stacks a tmpfs overlay on the host's root
# file system (shared read-only over 9p), brings up lo and vcan0, runs the job script written by the
# host inside that root, stores the job's exit code in the host-writable control share and powers off.
#
# Serial lines: ttyS0 is the kernel console and carries the job's stderr; ttyS1 carries its stdout.
# The control share (9p tag hildctl) holds guest.conf (CWD, SHARE_CWD, VERBOSE), job.sh; it receives rc.

PATH=/bin:/sbin
export PATH
NEWROOT=/newroot
CTL=$NEWROOT/run/hild-vcan

say() {
    echo "hild-vcan guest: $*" >/dev/console
}

# Stop the VM. Never returns: PID 1 must not exit (that would be a kernel panic).
halt_vm() {
    sync
    # The console is the job's stderr too: keep "reboot: Power down" off it unless asked for.
    [ "${VERBOSE:-0}" = 1 ] || echo 0 >/proc/sys/kernel/printk
    poweroff -f
    sleep 60
}

# Report a setup failure and stop; the host sees no rc file and reports the failure itself.
fail() {
    say "setup failed: $*"
    halt_vm
}

# 9p mount options: the read-only host root can be cached freely (cache=loose: nothing changes
# under the guest while it runs); a large msize cuts the number of round trips per read.
P9_RO="trans=virtio,version=9p2000.L,msize=512000,cache=loose,ro"
P9_RW="trans=virtio,version=9p2000.L,msize=512000"

/bin/busybox --install -s /bin
mkdir -p /proc /sys /dev /lower /ovl "$NEWROOT"
mount -t proc proc /proc || fail "mount /proc"
mount -t sysfs sysfs /sys || fail "mount /sys"
mount -t devtmpfs devtmpfs /dev || fail "mount /dev"

# Modules in dependency order, resolved on the host with modprobe --show-depends.
while read -r module; do
    [ -n "$module" ] || continue
    insmod "/lib/modules/$module" || fail "insmod $module"
done </etc/modules.load

# Host root, read-only, under a tmpfs overlay so that the job may write anywhere (writes vanish).
mount -t 9p -o "$P9_RO" hildroot /lower || fail "mount host root over 9p"
mount -t tmpfs -o mode=0755 tmpfs /ovl || fail "mount overlay tmpfs"
mkdir -p /ovl/upper /ovl/work
mount -t overlay overlay -o lowerdir=/lower,upperdir=/ovl/upper,workdir=/ovl/work "$NEWROOT" \
    || fail "mount overlay root"

# Kernel file systems inside the new root, as a normal boot would have them.
mount -t proc proc "$NEWROOT/proc" || fail "mount new /proc"
mount -t sysfs sysfs "$NEWROOT/sys" || fail "mount new /sys"
mount -t devtmpfs devtmpfs "$NEWROOT/dev" || fail "mount new /dev"
ln -s /proc/self/fd "$NEWROOT/dev/fd"
ln -s /proc/self/fd/0 "$NEWROOT/dev/stdin"
ln -s /proc/self/fd/1 "$NEWROOT/dev/stdout"
ln -s /proc/self/fd/2 "$NEWROOT/dev/stderr"
mkdir -p "$NEWROOT/dev/pts" "$NEWROOT/dev/shm"
mount -t devpts -o newinstance,ptmxmode=0666 devpts "$NEWROOT/dev/pts" || fail "mount /dev/pts"
mount -t tmpfs -o mode=1777 tmpfs "$NEWROOT/dev/shm" || fail "mount /dev/shm"
mount -t tmpfs -o mode=1777 tmpfs "$NEWROOT/tmp" || fail "mount /tmp"
mount -t tmpfs -o mode=0755 tmpfs "$NEWROOT/run" || fail "mount /run"
mkdir -p "$CTL"
mount -t 9p -o "$P9_RW" hildctl "$CTL" || fail "mount control share"

# shellcheck source=/dev/null
. "$CTL/guest.conf" || fail "read guest.conf"

# The caller's folder, read-write, so that what the job writes there lands on the host.
# (Its mount point may be missing: a folder under /tmp or /run, which are the guest's own.)
if [ "$SHARE_CWD" = 1 ]; then
    mkdir -p "$NEWROOT$CWD"
    mount -t 9p -o "$P9_RW,cache=loose" hildcwd "$NEWROOT$CWD" || fail "mount caller's folder $CWD"
fi

# Networking: loopback and the virtual CAN interface the tests use.
ip link set lo up || fail "ip link set lo up"
ip link add vcan0 type vcan || fail "ip link add vcan0 type vcan"
echo 1000 >/sys/class/net/vcan0/tx_queue_len || fail "set vcan0 txqueuelen 1000"
ip link set up vcan0 || fail "ip link set up vcan0"

# Raw output lines: no CR/LF translation, no echo, no hangup on a missing carrier.
stty -F /dev/ttyS0 raw -echo clocal
stty -F /dev/ttyS1 raw -echo clocal

# The job runs with the host's bash inside the new root; its exit code goes to the control share.
chroot "$NEWROOT" /bin/bash /run/hild-vcan/job.sh </dev/null >/dev/ttyS1 2>/dev/ttyS0
echo "$?" >"$CTL/rc.tmp" && mv "$CTL/rc.tmp" "$CTL/rc"

umount "$CTL"
if [ "$SHARE_CWD" = 1 ]; then
    umount "$NEWROOT$CWD" || say "could not unmount $CWD (a process of the job is still running?)"
fi
halt_vm
