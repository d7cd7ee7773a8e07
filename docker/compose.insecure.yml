# The insecure trial on one machine: plain HTTP, no SuperNode or SuperExec authentication, every
# listener on 127.0.0.1 (nothing reachable from another machine). An explicit overlay, never the
# default:
#
#   docker-compose -f docker/compose.yml -f docker/compose.insecure.yml up -d
#
# The secret and key mounts of compose.yml are pointed at /dev/null here (compose merges volumes by
# their container path), so this trial needs no certificates, keys or secrets on the host.
services:
  superlink:
    command:
      - --insecure
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "${SUPERLINK_PORT:-8000}"
      - --database
      - /state/superlink.db
      - --disable-runtime-dependency-installation
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/certs/server.pem:ro
      - /dev/null:/certs/server.key:ro
      - /dev/null:/secrets/superexec-serverapp:ro

  superexec-serverapp:
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/secrets/superexec-serverapp:ro

  supernode-0:
    command:
      - --insecure
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9094"
      - --node-config
      - partition-id=0 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/keys/supernode-0:ro
      - /dev/null:/secrets/superexec-0:ro

  superexec-0:
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9094
    volumes:
      - /dev/null:/secrets/superexec-0:ro

  supernode-1:
    command:
      - --insecure
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9095"
      - --node-config
      - partition-id=1 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/keys/supernode-1:ro
      - /dev/null:/secrets/superexec-1:ro

  superexec-1:
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9095
    volumes:
      - /dev/null:/secrets/superexec-1:ro

  supernode-2:
    command:
      - --insecure
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9096"
      - --node-config
      - partition-id=2 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/keys/supernode-2:ro
      - /dev/null:/secrets/superexec-2:ro

  superexec-2:
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9096
    volumes:
      - /dev/null:/secrets/superexec-2:ro

  supernode-3:
    command:
      - --insecure
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9097"
      - --node-config
      - partition-id=3 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/keys/supernode-3:ro
      - /dev/null:/secrets/superexec-3:ro

  superexec-3:
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9097
    volumes:
      - /dev/null:/secrets/superexec-3:ro

  supernode-4:
    command:
      - --insecure
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9098"
      - --node-config
      - partition-id=4 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/keys/supernode-4:ro
      - /dev/null:/secrets/superexec-4:ro

  superexec-4:
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9098
    volumes:
      - /dev/null:/secrets/superexec-4:ro

  supernode-5:
    command:
      - --insecure
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9099"
      - --node-config
      - partition-id=5 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/keys/supernode-5:ro
      - /dev/null:/secrets/superexec-5:ro

  superexec-5:
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9099
    volumes:
      - /dev/null:/secrets/superexec-5:ro

  supernode-6:
    command:
      - --insecure
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9100"
      - --node-config
      - partition-id=6 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - /dev/null:/certs/ca.crt:ro
      - /dev/null:/keys/supernode-6:ro
      - /dev/null:/secrets/superexec-6:ro

  superexec-6:
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9100
    volumes:
      - /dev/null:/secrets/superexec-6:ro
