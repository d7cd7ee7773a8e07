# MTF-Grasp on one Docker host: one SuperLink, the SuperExec that runs the ServerApp, and 7 robots,
# each a SuperNode plus the SuperExec that runs its ClientApps (Flower 1.42, `--isolation process`).
#
# Secure by default: TLS on the SuperLink's one port (Fleet, Control and Runtime APIs), SuperNode
# authentication (only registered robot keys are admitted) and SuperExec authentication (a shared
# secret per SuperExec link). Every container uses the host's network and binds 127.0.0.1 only,
# except the SuperLink when SUPERLINK_HOST says otherwise (e.g. 0.0.0.0 for robots on other
# machines: it is TLS + authentication either way). Nothing listens on another address.
#
#   bash docker/certs.sh && bash docker/node-keys.sh && bash docker/superexec-secrets.sh
#   docker-compose -f docker/compose.yml up -d superlink superexec-serverapp
#   for i in 0 1 2 3 4 5 6; do flwr supernode register docker/keys/supernode-$i.pub mtf-docker; done
#   docker-compose -f docker/compose.yml up -d
#
# The insecure trial (plain HTTP, no authentication, still 127.0.0.1 only) is an explicit overlay:
#   docker-compose -f docker/compose.yml -f docker/compose.insecure.yml up -d
#
# Private keys and secrets are bind-mounted read-only and must be readable by the images' user
# (uid 49999) and nobody else: the scripts write them 0600, and KEY_OWNER=49999:49999 (as root)
# hands them to that user.
# Each robot's data: ${ROBOT_DATA:-./robot-data}/robot-<i>, read-only at /data in superexec-<i>
# (node config data-dir="/data"). The final model the server delivers: the named volume
# models-<i> at /models in superexec-<i> (node config model-dir="/models"). The server's test set:
# ${SERVER_DATA:-./server-data} at /data in superexec-serverapp (run config data-dir="/data").
# Results: the named volume `results` at /results (run config output-dir="/results").
# Base images (build arguments BASE_IMAGE): Flower's official ones unless SUPERLINK_BASE_IMAGE,
# SUPEREXEC_BASE_IMAGE and SUPERNODE_IMAGE name others (docker/e2e.sh builds stand-ins).
# Step by step: docs/deployment.md. End to end, checked: docker/e2e.sh.

x-superexec: &superexec
  image: mtf-grasp-superexec:${MTF_GRASP_VERSION:-0.2.0}
  build:
    context: ..
    dockerfile: docker/superexec.Dockerfile
    network: host
    args:
      BASE_IMAGE: ${SUPEREXEC_BASE_IMAGE:-flwr/superexec:1.42.0}
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
  network_mode: host
  restart: on-failure:5
  stop_signal: SIGINT

x-supernode: &supernode
  image: ${SUPERNODE_IMAGE:-flwr/supernode:1.42.0}
  entrypoint: ["flower-supernode"]
  network_mode: host
  restart: on-failure:5
  depends_on:
    - superlink

services:
  superlink:
    image: mtf-grasp-superlink:${MTF_GRASP_VERSION:-0.2.0}
    build:
      context: ..
      dockerfile: docker/superlink.Dockerfile
      network: host
      args:
        BASE_IMAGE: ${SUPERLINK_BASE_IMAGE:-flwr/superlink:1.42.0}
    network_mode: host
    # one port serves the Fleet API (SuperNodes), the Control API (flwr CLI) and the Runtime API
    # (the ServerApp's SuperExec)
    command:
      - --isolation
      - process
      - --host
      - ${SUPERLINK_HOST:-127.0.0.1}
      - --port
      - "${SUPERLINK_PORT:-8000}"
      # runs and registered robot keys survive a restart; SUPERLINK_DATABASE=:flwr-in-memory: keeps
      # them in memory instead (a one-off trial: docker/e2e.sh, as mtf-grasp deploy-local does)
      - --database
      - ${SUPERLINK_DATABASE:-/state/superlink.db}
      - --disable-runtime-dependency-installation
      - --ssl-ca-certfile
      - /certs/ca.crt
      - --ssl-certfile
      - /certs/server.pem
      - --ssl-keyfile
      - /certs/server.key
      - --enable-supernode-auth
      - --superexec-auth-secret-file
      - /secrets/superexec-serverapp
    volumes:
      - superlink-state:/state
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${CERTS_DIR:-./certs}/server.pem:/certs/server.pem:ro
      - ${CERTS_DIR:-./certs}/server.key:/certs/server.key:ro
      - ${SECRETS_DIR:-./secrets}/superexec-serverapp:/secrets/superexec-serverapp:ro
    restart: unless-stopped

  superexec-serverapp:
    <<: *superexec
    # the only folders a submitted run config may name for the ServerApp to read or write
    # (data-dir, categories, initial-model, resume-from, output-dir); docs/security.md
    environment:
      MTF_GRASP_SERVER_ROOT: /data:/results
    command:
      - --root-certificates
      - /certs/ca.crt
      - --runtime-api-address
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --superexec-auth-secret-file
      - /secrets/superexec-serverapp
    volumes:
      - ${SERVER_DATA:-./server-data}:/data:ro
      - results:/results
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${SECRETS_DIR:-./secrets}/superexec-serverapp:/secrets/superexec-serverapp:ro
    depends_on:
      - superlink

  supernode-0:
    <<: *supernode
    command:
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --root-certificates
      - /certs/ca.crt
      - --auth-supernode-private-key
      - /keys/supernode-0
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9094"
      - --superexec-auth-secret-file
      - /secrets/superexec-0
      - --node-config
      - partition-id=0 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${KEYS_DIR:-./keys}/supernode-0:/keys/supernode-0:ro
      - ${SECRETS_DIR:-./secrets}/superexec-0:/secrets/superexec-0:ro

  superexec-0:
    <<: *superexec
    # the Runtime API between a robot's SuperNode and its SuperExec stays on the robot (loopback),
    # authenticated by their shared secret
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9094
      - --superexec-auth-secret-file
      - /secrets/superexec-0
    volumes:
      - ${ROBOT_DATA:-./robot-data}/robot-0:/data:ro
      - models-0:/models
      - ${SECRETS_DIR:-./secrets}/superexec-0:/secrets/superexec-0:ro
    depends_on:
      - supernode-0

  supernode-1:
    <<: *supernode
    command:
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --root-certificates
      - /certs/ca.crt
      - --auth-supernode-private-key
      - /keys/supernode-1
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9095"
      - --superexec-auth-secret-file
      - /secrets/superexec-1
      - --node-config
      - partition-id=1 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${KEYS_DIR:-./keys}/supernode-1:/keys/supernode-1:ro
      - ${SECRETS_DIR:-./secrets}/superexec-1:/secrets/superexec-1:ro

  superexec-1:
    <<: *superexec
    # the Runtime API between a robot's SuperNode and its SuperExec stays on the robot (loopback),
    # authenticated by their shared secret
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9095
      - --superexec-auth-secret-file
      - /secrets/superexec-1
    volumes:
      - ${ROBOT_DATA:-./robot-data}/robot-1:/data:ro
      - models-1:/models
      - ${SECRETS_DIR:-./secrets}/superexec-1:/secrets/superexec-1:ro
    depends_on:
      - supernode-1

  supernode-2:
    <<: *supernode
    command:
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --root-certificates
      - /certs/ca.crt
      - --auth-supernode-private-key
      - /keys/supernode-2
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9096"
      - --superexec-auth-secret-file
      - /secrets/superexec-2
      - --node-config
      - partition-id=2 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${KEYS_DIR:-./keys}/supernode-2:/keys/supernode-2:ro
      - ${SECRETS_DIR:-./secrets}/superexec-2:/secrets/superexec-2:ro

  superexec-2:
    <<: *superexec
    # the Runtime API between a robot's SuperNode and its SuperExec stays on the robot (loopback),
    # authenticated by their shared secret
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9096
      - --superexec-auth-secret-file
      - /secrets/superexec-2
    volumes:
      - ${ROBOT_DATA:-./robot-data}/robot-2:/data:ro
      - models-2:/models
      - ${SECRETS_DIR:-./secrets}/superexec-2:/secrets/superexec-2:ro
    depends_on:
      - supernode-2

  supernode-3:
    <<: *supernode
    command:
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --root-certificates
      - /certs/ca.crt
      - --auth-supernode-private-key
      - /keys/supernode-3
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9097"
      - --superexec-auth-secret-file
      - /secrets/superexec-3
      - --node-config
      - partition-id=3 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${KEYS_DIR:-./keys}/supernode-3:/keys/supernode-3:ro
      - ${SECRETS_DIR:-./secrets}/superexec-3:/secrets/superexec-3:ro

  superexec-3:
    <<: *superexec
    # the Runtime API between a robot's SuperNode and its SuperExec stays on the robot (loopback),
    # authenticated by their shared secret
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9097
      - --superexec-auth-secret-file
      - /secrets/superexec-3
    volumes:
      - ${ROBOT_DATA:-./robot-data}/robot-3:/data:ro
      - models-3:/models
      - ${SECRETS_DIR:-./secrets}/superexec-3:/secrets/superexec-3:ro
    depends_on:
      - supernode-3

  supernode-4:
    <<: *supernode
    command:
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --root-certificates
      - /certs/ca.crt
      - --auth-supernode-private-key
      - /keys/supernode-4
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9098"
      - --superexec-auth-secret-file
      - /secrets/superexec-4
      - --node-config
      - partition-id=4 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${KEYS_DIR:-./keys}/supernode-4:/keys/supernode-4:ro
      - ${SECRETS_DIR:-./secrets}/superexec-4:/secrets/superexec-4:ro

  superexec-4:
    <<: *superexec
    # the Runtime API between a robot's SuperNode and its SuperExec stays on the robot (loopback),
    # authenticated by their shared secret
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9098
      - --superexec-auth-secret-file
      - /secrets/superexec-4
    volumes:
      - ${ROBOT_DATA:-./robot-data}/robot-4:/data:ro
      - models-4:/models
      - ${SECRETS_DIR:-./secrets}/superexec-4:/secrets/superexec-4:ro
    depends_on:
      - supernode-4

  supernode-5:
    <<: *supernode
    command:
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --root-certificates
      - /certs/ca.crt
      - --auth-supernode-private-key
      - /keys/supernode-5
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9099"
      - --superexec-auth-secret-file
      - /secrets/superexec-5
      - --node-config
      - partition-id=5 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${KEYS_DIR:-./keys}/supernode-5:/keys/supernode-5:ro
      - ${SECRETS_DIR:-./secrets}/superexec-5:/secrets/superexec-5:ro

  superexec-5:
    <<: *superexec
    # the Runtime API between a robot's SuperNode and its SuperExec stays on the robot (loopback),
    # authenticated by their shared secret
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9099
      - --superexec-auth-secret-file
      - /secrets/superexec-5
    volumes:
      - ${ROBOT_DATA:-./robot-data}/robot-5:/data:ro
      - models-5:/models
      - ${SECRETS_DIR:-./secrets}/superexec-5:/secrets/superexec-5:ro
    depends_on:
      - supernode-5

  supernode-6:
    <<: *supernode
    command:
      - --superlink
      - 127.0.0.1:${SUPERLINK_PORT:-8000}
      - --root-certificates
      - /certs/ca.crt
      - --auth-supernode-private-key
      - /keys/supernode-6
      - --isolation
      - process
      - --host
      - 127.0.0.1
      - --port
      - "9100"
      - --superexec-auth-secret-file
      - /secrets/superexec-6
      - --node-config
      - partition-id=6 num-partitions=7 data-dir="/data" model-dir="/models"
    volumes:
      - ${CERTS_DIR:-./certs}/ca.crt:/certs/ca.crt:ro
      - ${KEYS_DIR:-./keys}/supernode-6:/keys/supernode-6:ro
      - ${SECRETS_DIR:-./secrets}/superexec-6:/secrets/superexec-6:ro

  superexec-6:
    <<: *superexec
    # the Runtime API between a robot's SuperNode and its SuperExec stays on the robot (loopback),
    # authenticated by their shared secret
    command:
      - --insecure
      - --runtime-api-address
      - 127.0.0.1:9100
      - --superexec-auth-secret-file
      - /secrets/superexec-6
    volumes:
      - ${ROBOT_DATA:-./robot-data}/robot-6:/data:ro
      - models-6:/models
      - ${SECRETS_DIR:-./secrets}/superexec-6:/secrets/superexec-6:ro
    depends_on:
      - supernode-6

volumes:
  superlink-state:
  results:
  models-0:
  models-1:
  models-2:
  models-3:
  models-4:
  models-5:
  models-6:
