#!/usr/bin/env bash
# A clean set-up as a user without root or sudo, on Debian 12's system Python (PEP 668), with
# libblis hidden from the user's view of /usr/lib (an overlay whiteout in a mount namespace).
set -euo pipefail
U=newuser; H=/home/$U
id $U >/dev/null 2>&1 || useradd -m -s /bin/bash $U
rm -rf $H/alldaynav && git clone -q /work/main $H/alldaynav && chown -R $U:$U $H/alldaynav
echo "== $(date -u +%T) rustup as $U"
runuser -u $U -- env -i HOME=$H PATH=/usr/bin:/bin bash -c 'cd ~ && [ -x ~/.cargo/bin/cargo ] || { curl -sSf -o /tmp/rustup-init-$USER https://static.rust-lang.org/rustup/dist/x86_64-unknown-linux-gnu/rustup-init && chmod +x /tmp/rustup-init-$USER && /tmp/rustup-init-$USER -y -q --profile minimal --default-toolchain 1.95.0 >/dev/null; }; ~/.cargo/bin/cargo --version'
rm -rf /tmp/ov && mkdir -p /tmp/ov/up /tmp/ov/work
for f in libblis.so libblis.so.4 libblis.a blis-openmp blis-pthread; do mknod /tmp/ov/up/$f c 0 0; done
unshare -m bash -c '
  mount -t overlay overlay -o lowerdir=/usr/lib/x86_64-linux-gnu,upperdir=/tmp/ov/up,workdir=/tmp/ov/work /usr/lib/x86_64-linux-gnu
  ls /usr/lib/x86_64-linux-gnu | grep -c blis || true
  runuser -u newuser -- env -i HOME=/home/newuser USER=newuser PATH=/home/newuser/.cargo/bin:/usr/bin:/bin bash -c "
    set -euo pipefail; cd ~/alldaynav
    echo \"== \$(date -u +%T) id: \$(id)\"; echo \"python3: \$(command -v python3) \$(python3 --version)\"
    echo \"== \$(date -u +%T) README command 1: scripts/run-main.sh\"
    /usr/bin/time -f \"run-main wall %e s\" scripts/run-main.sh
    echo \"== \$(date -u +%T) alldaynav --version: \$(~/.local/bin/alldaynav --version)\"
    ldd ~/.cache/alldaynav/target/tuned/alldaynav | grep -c blis || echo \"no libblis linked\"
    echo \"== \$(date -u +%T) README command 2: scripts/test.sh\"
    /usr/bin/time -f \"test wall %e s\" scripts/test.sh
    echo \"== \$(date -u +%T) done\"
  "
'
