import sys
sys.path.insert(0, "bench")
import common
run = common.WORK / "paper_study" / "n5000_hertz_nu0.35" / "run"
for rho0, n in ((0.75, 20), (0.90, 10)):
    bed, h, rho = common.written_state(run, rho0, common.die_radius_for(5000))
    d = 0.3857 / 125      # the study's step: (1 - 0.6143) / 125
    sc = common.write_scene(common.Path(f"/tmp/try/w5000_{rho0}/scene.toml"), bed_file=bed,
                            die_radius=common.die_radius_for(5000), height=h,
                            final_density=min(1.0, rho + n * d), steps=n, nu=0.35,
                            contact="hertz")
    print(sc, rho, rho + n * d)
