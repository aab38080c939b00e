<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="41.121925" y="-144.378363" z="95.718565" active="1" name="chin"/>
 <point x="8.571855" y="-101.653645" z="94.541299" active="1" name="mouth_left"/>
 <point x="55.495417" y="-93.325325" z="103.987035" active="1" name="mouth_right"/>
 <point x="21.278093" y="-67.636093" z="118.050202" active="1" name="nose_tip"/>
 <point x="-19.846444" y="-41.902443" z="62.806014" active="1" name="left_eye_left"/>
 <point x="7.197049" y="-37.075833" z="84.764365" active="1" name="left_eye_right"/>
 <point x="17.994175" y="-29.290440" z="95.931030" active="1" name="nose_bridge"/>
 <point x="37.860410" y="-32.523208" z="91.753329" active="1" name="right_eye_left"/>
 <point x="68.614339" y="-23.464233" z="82.315490" active="1" name="right_eye_right"/>
</PickedPoints>
