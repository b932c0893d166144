# Envoy in front of the vln-server replicas: every request carrying `x-episode-id` is hashed
# onto the ring of replicas (ring_hash), so all unary calls of one episode reach the replica
# that holds its session; the Episode stream is one HTTP/2 stream, pinned by construction.
# Replicas are discovered through the headless Service (one A record per ready pod) and
# actively health-checked with grpc.health.v1.
admin:
  address:
    socket_address: { address: 127.0.0.1, port_value: 9901 }
static_resources:
  listeners:
    - name: grpc
      address:
        socket_address: { address: 0.0.0.0, port_value: 8080 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: vln
                codec_type: HTTP2
                http2_protocol_options:
                  max_concurrent_streams: 1024
                # Long-lived Episode streams: no idle cut while a robot thinks.
                stream_idle_timeout: 900s
                route_config:
                  name: vln
                  virtual_hosts:
                    - name: vln
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/vln.v1.Navigator/" }
                          route:
                            cluster: vln_server
                            timeout: 0s
                            hash_policy:
                              - header:
                                  header_name: x-episode-id
                            # Only failures where the request never ran are retried (a Step is
                            # not idempotent); the retry goes to another replica, which rebuilds
                            # the session from Redis.
                            retry_policy:
                              retry_on: connect-failure,refused-stream,unavailable
                              num_retries: 2
                              retry_host_predicate:
                                - name: envoy.retry_host_predicates.previous_hosts
                                  typed_config:
                                    "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                              host_selection_retry_max_attempts: 3
                        - match: { prefix: "/" }
                          route:
                            cluster: vln_server
                            timeout: 30s
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
  clusters:
    - name: vln_server
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      dns_refresh_rate: 5s
      respect_dns_ttl: false
      connect_timeout: 1s
      lb_policy: RING_HASH
      ring_hash_lb_config:
        minimum_ring_size: 1024
        maximum_ring_size: 16384
        hash_function: XX_HASH
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options:
              max_concurrent_streams: 1024
      load_assignment:
        cluster_name: vln_server
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address:
                      address: vln-server-headless.vln.svc.cluster.local
                      port_value: 50051
      health_checks:
        - timeout: 1s
          interval: 2s
          unhealthy_threshold: 2
          healthy_threshold: 1
          no_traffic_interval: 5s
          grpc_health_check:
            service_name: vln.v1.Navigator
      outlier_detection:
        consecutive_gateway_failure: 3
        interval: 5s
        base_ejection_time: 30s
        max_ejection_percent: 50
