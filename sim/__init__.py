"""The bench ECU: an APU "truth" plant, operating profiles, fault injection, the
ECU's frame schedule, and players that put frames on a bus or into a file.

It may use the gateway's wire contract (gateway.contract: the DBC and its names);
the gateway never imports anything from here.
"""
