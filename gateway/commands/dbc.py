"""`apugw dbc`: where the wire contract is, and a check of a DBC against what the gateway needs."""

from __future__ import annotations

from gateway.contract import cycle_time_s, default_dbc_path, e2e_data_id, load_database


class DbcCommand:
    help = "show the DBC in use (path, messages, ids, cycle times) or check another one"

    def add_arguments(self, parser):
        parser.add_argument("--dbc", help="DBC file to check (default: the shipped one)")
        parser.add_argument("--path", action="store_true", help="print only the path of the shipped DBC")

    def run(self, args) -> int:
        if args.path:
            print(default_dbc_path())
            return 0
        path = args.dbc or default_dbc_path()
        db = load_database(path)
        print(f"{path}: loads in strict mode and has every message and signal the gateway needs")
        print(f"{'message':24s} {'id':>11s} {'ext':>4s} {'dlc':>4s} {'cycle':>8s} {'e2e id':>7s}  sender")
        for m in db.messages:
            ct = cycle_time_s(m)
            print(f"{m.name:24s} {m.frame_id:#11x} {'yes' if m.is_extended_frame else 'no':>4s} {m.length:4d} "
                  f"{(f'{ct * 1000:.0f} ms' if ct else 'event'):>8s} {e2e_data_id(m) or '-':>7}  {','.join(m.senders)}")
        return 0
