"""Version 1 of the federation wire protocol.

``federation_pb2`` holds the messages (it needs only ``protobuf``); ``federation_pb2_grpc`` holds
the service stubs (it needs ``grpcio``). Both are generated from ``federation.proto`` by
``scripts/gen_proto.sh``: do not edit them by hand, and import neither here, so that importing the
messages never pulls in grpc.
"""
